//! The OpenAPI document: its header, and what the handlers' annotations leave out, added to
//! every operation so that generated clients get it right: the bearer scheme and the errors of
//! every authenticated route, `Idempotency-Key` on POSTs, binary bodies as binary strings,
//! the response headers (`x-request-id` on all, `ETag` and 304 on files and pictures,
//! `Retry-After` on 429 and 503), and the closed sets of strings (error codes, task kinds and
//! statuses) as enums.

use utoipa::openapi::header::HeaderBuilder;
use utoipa::openapi::schema::{KnownFormat, ObjectBuilder, Schema, SchemaFormat, Type};
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::openapi::{OpenApi as OpenApiDoc, RefOr};
use utoipa::{Modify, OpenApi};

use crate::error::ErrorCode;
use trestle_core::TaskKind;

#[derive(OpenApi)]
#[openapi(
    info(
        title = "Trestle",
        description = "Bridge and structure inspection: photos in, every physical defect out once, with every photo it appears in.\n\nEvery `/v1` route needs `Authorization: Bearer <key>`; the scope each requires is listed under its security requirement. Errors are always `{\"error\": {\"code\", \"message\", \"type\", \"request_id\"}}`.",
    ),
    modifiers(&SecurityAndErrors),
    tags(
        (name = "assets", description = "Structures under inspection"),
        (name = "surveys", description = "Inspections of an asset"),
        (name = "images", description = "Photos"),
        (name = "detections", description = "Defects and utilities found in photos"),
        (name = "chains", description = "One physical defect each, with every photo it appears in; matched pairs; the COCO export"),
        (name = "pictures", description = "Overlays and views to look at: detections drawn on a photo, a chain across its photos, a matched pair"),
        (name = "tasks", description = "Queued work"),
        (name = "events", description = "What changes, as it happens: a Server-Sent Events stream, and webhooks"),
        (name = "keys", description = "API keys"),
        (name = "ops", description = "Health, readiness and metrics"),
    ),
    components(schemas(crate::error::ErrorBody))
)]
pub struct ApiDoc;

/// Adds the bearer scheme, and to every authenticated operation the errors it can return.
struct SecurityAndErrors;

impl Modify for SecurityAndErrors {
    fn modify(&self, openapi: &mut OpenApiDoc) {
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "api_key",
            SecurityScheme::Http(
                HttpBuilder::new()
                    .scheme(HttpAuthScheme::Bearer)
                    .bearer_format("trk_…")
                    .build(),
            ),
        );
        let common = [
            ("400", "Bad request: malformed JSON, parameter or form"),
            ("401", "Missing, unknown, revoked or expired API key"),
            (
                "403",
                "The key lacks the scope, or is restricted to other assets",
            ),
            ("404", "Not found (or on an asset the key may not see)"),
            ("408", "The request ran past its deadline"),
            ("413", "The body is over its limit"),
            ("415", "Wrong content type"),
            ("429", "Rate limited; see Retry-After"),
            ("500", "Internal error"),
            ("503", "Queue full or shutting down; see Retry-After"),
            ("507", "Out of storage"),
        ];
        for (path, item) in openapi.paths.paths.iter_mut() {
            if let Some(op) = item.post.as_mut().filter(|op| op.security.is_some()) {
                if !path.ends_with("/images") {
                    idempotent(op);
                }
            }
            for op in operations_mut(item) {
                if op.security.is_none() {
                    continue;
                }
                for (code, description) in common {
                    op.responses
                        .responses
                        .entry(code.to_string())
                        .or_insert_with(|| error_response(description));
                }
            }
        }
    }
}

/// The operations of a path, whatever their method.
fn operations_mut(
    item: &mut utoipa::openapi::PathItem,
) -> impl Iterator<Item = &mut utoipa::openapi::path::Operation> {
    [
        &mut item.get,
        &mut item.post,
        &mut item.put,
        &mut item.patch,
        &mut item.delete,
    ]
    .into_iter()
    .flatten()
}

/// An error answer: the error table's body.
fn error_response(description: &str) -> RefOr<utoipa::openapi::Response> {
    RefOr::T(
        utoipa::openapi::ResponseBuilder::new()
            .description(description)
            .content(
                "application/json",
                utoipa::openapi::ContentBuilder::new()
                    .schema(Some(utoipa::openapi::Ref::from_schema_name("ErrorBody")))
                    .build(),
            )
            .build(),
    )
}

/// A POST that takes an `Idempotency-Key` (`api::idempotency`): the header and its 409s.
fn idempotent(op: &mut utoipa::openapi::path::Operation) {
    use utoipa::openapi::path::{ParameterBuilder, ParameterIn};
    use utoipa::openapi::schema::{ObjectBuilder, Type};
    use utoipa::openapi::Required;
    let header = ParameterBuilder::new()
        .name("Idempotency-Key")
        .parameter_in(ParameterIn::Header)
        .required(Required::False)
        .description(Some(
            "Sent again with a retry of this POST (same API key, same body): the first answer is given again (with `idempotent-replayed: true`) and nothing is done twice. Kept `limits.idempotency_hours` (24 h); a 5xx is not kept.",
        ))
        .schema(Some(
            ObjectBuilder::new()
                .schema_type(Type::String)
                .min_length(Some(1))
                .max_length(Some(255))
                .pattern(Some("^[!-~]+$")),
        ))
        .build();
    op.parameters.get_or_insert_with(Vec::new).push(header);
    op.responses
        .responses
        .entry("409".to_string())
        .or_insert_with(|| {
            error_response("`idempotency_key_reused` (the key was sent with another request) or `idempotency_key_in_use` (its first request still runs; see Retry-After)")
        });
}

/// Everything `ApiDoc`'s modifiers cannot reach: the routes join the document after them.
pub fn finish(doc: &mut OpenApiDoc) {
    SecurityAndErrors.modify(doc);
    binary_bodies(doc);
    response_headers(doc);
    let codes: Vec<&str> = ErrorCode::ALL.iter().map(|c| c.as_str()).collect();
    let kinds: Vec<&str> = TaskKind::ALL.iter().map(|k| k.as_str()).collect();
    for (schema, property, values) in [
        ("ErrorDetail", "code", &codes[..]),
        ("Task", "status", crate::store::tasks::STATUSES),
        ("Task", "kind", &kinds[..]),
        ("TaskSummary", "status", crate::store::tasks::STATUSES),
        ("TaskSummary", "kind", &kinds[..]),
    ] {
        enumerate(doc, schema, property, values);
    }
}

/// A photo, a thumbnail, a picture or the metrics text: a string of bytes, not JSON.
fn binary_bodies(doc: &mut OpenApiDoc) {
    for item in doc.paths.paths.values_mut() {
        for op in operations_mut(item) {
            for response in op.responses.responses.values_mut() {
                let RefOr::T(response) = response else {
                    continue;
                };
                for (media, content) in response.content.iter_mut() {
                    if media.starts_with("application/json") {
                        continue;
                    }
                    let format = if media.starts_with("text/") {
                        None
                    } else {
                        Some(SchemaFormat::KnownFormat(KnownFormat::Binary))
                    };
                    content.schema = Some(RefOr::T(Schema::Object(
                        ObjectBuilder::new()
                            .schema_type(Type::String)
                            .format(format)
                            .build(),
                    )));
                }
            }
        }
    }
}

fn string_header(description: &str) -> utoipa::openapi::header::Header {
    HeaderBuilder::new()
        .schema(ObjectBuilder::new().schema_type(Type::String))
        .description(Some(description))
        .build()
}

/// `x-request-id` on every answer; `ETag` and 304 where an answer has one (photos,
/// thumbnails, pictures); `Retry-After` on 429 and 503; `Content-Disposition` on a photo.
fn response_headers(doc: &mut OpenApiDoc) {
    use utoipa::openapi::ResponseBuilder;
    for (path, item) in doc.paths.paths.iter_mut() {
        let cached = path.ends_with("/file")
            || path.ends_with("/thumbnail")
            || path.ends_with(".png")
            || path.ends_with(".jpg");
        for op in operations_mut(item) {
            if cached {
                op.responses
                    .responses
                    .entry("304".into())
                    .or_insert_with(|| {
                        RefOr::T(
                            ResponseBuilder::new()
                                .description("Not modified: `If-None-Match` holds the current ETag")
                                .header("ETag", string_header("The answer's entity tag"))
                                .build(),
                        )
                    });
            }
            for (status, response) in op.responses.responses.iter_mut() {
                let RefOr::T(response) = response else {
                    continue;
                };
                response.headers.insert(
                    "x-request-id".into(),
                    string_header("The request's id, as in the logs and error bodies (sent by the client, or made up)"),
                );
                if status == "429" || status == "503" {
                    response.headers.insert(
                        "Retry-After".into(),
                        string_header("Seconds to wait before asking again"),
                    );
                }
                if cached && status == "200" {
                    response.headers.insert(
                        "ETag".into(),
                        string_header(
                            "Changes whenever the content does; send it back as `If-None-Match`",
                        ),
                    );
                    if path.ends_with("/file") {
                        response.headers.insert(
                            "Content-Disposition".into(),
                            string_header("`attachment` with the photo's file name"),
                        );
                    }
                }
            }
        }
    }
}

/// A string property of a component schema given its closed set of values.
fn enumerate(doc: &mut OpenApiDoc, schema: &str, property: &str, values: &[&str]) {
    let Some(components) = doc.components.as_mut() else {
        return;
    };
    let Some(RefOr::T(Schema::Object(object))) = components.schemas.get_mut(schema) else {
        return;
    };
    if let Some(RefOr::T(Schema::Object(field))) = object.properties.get_mut(property) {
        field.enum_values = Some(values.iter().map(|v| serde_json::json!(v)).collect());
    }
}
