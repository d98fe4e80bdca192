//! `Idempotency-Key` on POSTs. A client that sends a POST again with the same key (with the
//! same API key) and the same body gets the first answer again, and nothing is done twice; the
//! same key with another request is refused (409), as is a key whose first request still runs.
//! Answers are kept `limits.idempotency_hours`; a server error is not kept, so a retry runs
//! again. Photo uploads are idempotent by their content instead: the same photos sent again are
//! answered with the images already stored (`duplicate`), not stored twice.

use axum::body::Body;
use axum::extract::{Request, State};
use axum::http::header::CONTENT_TYPE;
use axum::http::{HeaderValue, Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use sha2::{Digest, Sha256};

use super::AppState;
use crate::error::{ApiError, ErrorCode};
use crate::store::idempotency::{self, Answer, Claim};
use crate::store::{now_ms, Db};

pub const HEADER: &str = "idempotency-key";
/// On a replayed answer: `true`.
pub const REPLAYED: &str = "idempotent-replayed";
const MAX_LEN: usize = 255;

fn acceptable(key: &str) -> bool {
    !key.is_empty() && key.len() <= MAX_LEN && key.bytes().all(|b| (0x21..=0x7e).contains(&b))
}

/// What identifies a request for its key: method, path and query, content type and body.
fn request_hash(request: &axum::http::request::Parts, body: &[u8]) -> String {
    let mut h = Sha256::new();
    for part in [
        request.method.as_str().as_bytes(),
        request.uri.to_string().as_bytes(),
        request
            .headers
            .get(CONTENT_TYPE)
            .map_or(&b""[..], HeaderValue::as_bytes),
        body,
    ] {
        h.update((part.len() as u64).to_le_bytes());
        h.update(part);
    }
    hex::encode(h.finalize())
}

/// A claimed key: given back unanswered if the request is dropped before its answer is kept
/// (its deadline, a client gone), so that a retry runs again.
struct Claimed {
    db: Db,
    key_id: i64,
    key: String,
    answered: bool,
}

impl Drop for Claimed {
    fn drop(&mut self) {
        if self.answered {
            return;
        }
        let (db, key_id, key) = (self.db.clone(), self.key_id, std::mem::take(&mut self.key));
        if let Ok(runtime) = tokio::runtime::Handle::try_current() {
            runtime.spawn(async move {
                if let Err(e) = idempotency::release(&db, key_id, &key).await {
                    tracing::warn!(error = %e, "giving back an idempotency key");
                }
            });
        }
    }
}

fn replay(answer: Answer) -> Response {
    let status = StatusCode::from_u16(answer.status).unwrap_or(StatusCode::OK);
    let mut response = (status, answer.body).into_response();
    let headers = response.headers_mut();
    if let Some(value) = answer
        .content_type
        .as_deref()
        .and_then(|c| HeaderValue::from_str(c).ok())
    {
        headers.insert(CONTENT_TYPE, value);
    }
    headers.insert(REPLAYED, HeaderValue::from_static("true"));
    response
}

pub async fn layer(State(state): State<AppState>, request: Request, next: Next) -> Response {
    if request.method() != Method::POST || super::is_upload(&request) {
        return next.run(request).await;
    }
    let Some(value) = request.headers().get(HEADER) else {
        return next.run(request).await;
    };
    let Some(key) = value
        .to_str()
        .ok()
        .filter(|k| acceptable(k))
        .map(str::to_string)
    else {
        return ApiError::new(
            ErrorCode::InvalidIdempotencyKey,
            "`Idempotency-Key` must be 1 to 255 visible ASCII characters",
        )
        .into_response();
    };
    // Only a live key's requests are kept; the handler answers any other.
    let db = state.app.db.clone();
    let caller = match super::auth::bearer(request.headers()) {
        Ok(t) => crate::keys::authenticate(&db, t).await.ok(),
        Err(_) => None,
    };
    let Some(caller) = caller else {
        return next.run(request).await;
    };
    let (mut parts, body) = request.into_parts();
    // The handler's extractor takes the key from here instead of looking it up again.
    parts
        .extensions
        .insert(super::auth::Authenticated(caller.clone()));
    let bytes = match axum::body::to_bytes(body, usize::MAX).await {
        Ok(bytes) => bytes,
        Err(e) => {
            let too_large = std::error::Error::source(&e)
                .is_some_and(|s| s.is::<http_body_util::LengthLimitError>());
            return if too_large {
                ApiError::new(ErrorCode::PayloadTooLarge, "the body is over its limit")
            } else {
                ApiError::new(ErrorCode::BadRequest, format!("reading the body: {e}"))
            }
            .into_response();
        }
    };
    let hash = request_hash(&parts, &bytes);
    let limits = &state.app.config.limits;
    let now = now_ms();
    let kept_ms = crate::store::hours_ms(limits.idempotency_hours);
    let deadline_ms = i64::try_from((limits.request_timeout_secs + 60) * 1000).unwrap_or(i64::MAX);
    let claim = idempotency::claim(
        &db,
        caller.key_id,
        &key,
        &hash,
        now,
        now.saturating_sub(kept_ms),
        now.saturating_sub(deadline_ms),
    )
    .await;
    match claim {
        Err(e) => ApiError::from(e).into_response(),
        Ok(Claim::InFlight) => ApiError::new(
            ErrorCode::IdempotencyKeyInUse,
            "a request with this Idempotency-Key is still running; ask again shortly",
        )
        .retry_after(1)
        .into_response(),
        Ok(Claim::Answered(answer)) if answer.request_hash != hash => ApiError::new(
            ErrorCode::IdempotencyKeyReused,
            "this Idempotency-Key was used for another request (method, path or body)",
        )
        .into_response(),
        Ok(Claim::Answered(answer)) => replay(answer),
        Ok(Claim::New) => {
            let mut claimed = Claimed {
                db: db.clone(),
                key_id: caller.key_id,
                key,
                answered: false,
            };
            let response = next
                .run(Request::from_parts(parts, Body::from(bytes)))
                .await;
            let (parts, body) = response.into_parts();
            let body = match axum::body::to_bytes(body, usize::MAX).await {
                Ok(body) => body,
                Err(e) => {
                    return ApiError::internal(format!("reading an answer: {e}")).into_response()
                }
            };
            if !parts.status.is_server_error() {
                let content_type = parts
                    .headers
                    .get(CONTENT_TYPE)
                    .and_then(|v| v.to_str().ok());
                match idempotency::answer(
                    &db,
                    claimed.key_id,
                    &claimed.key,
                    parts.status.as_u16(),
                    content_type,
                    &body,
                )
                .await
                {
                    Ok(()) => claimed.answered = true,
                    Err(e) => tracing::warn!(error = %e, "keeping an idempotent answer"),
                }
            }
            Response::from_parts(parts, Body::from(body))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_visible_ascii_up_to_255() {
        assert!(acceptable("b7c2-41e0_retry:1"));
        assert!(acceptable(&"k".repeat(255)));
        assert!(!acceptable(""));
        assert!(!acceptable(&"k".repeat(256)));
        assert!(!acceptable("two words"));
        assert!(!acceptable("clé"));
    }
}
