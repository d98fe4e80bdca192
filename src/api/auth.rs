//! Bearer authentication and per-key rate limits. What a key may do, and the keys
//! themselves, are `crate::keys`.

use std::collections::HashMap;
use std::marker::PhantomData;
use std::sync::Mutex;
use std::time::Instant;

use axum::extract::FromRequestParts;
use axum::http::header::AUTHORIZATION;
use axum::http::request::Parts;

use super::AppState;
use crate::error::{ApiError, ApiResult, ErrorCode};
use crate::keys::{self, Refusal};

pub use crate::keys::{scope, Caller, RequiredScope, Scope};

impl Caller {
    /// A resource of an asset the key may not see answers as if it did not exist.
    pub fn check_asset(&self, asset_id: i64, not_found: ApiError) -> ApiResult<()> {
        if self.can_see(asset_id) {
            Ok(())
        } else {
            Err(not_found)
        }
    }
}

/// A caller holding scope `S`; extracting it fails with 401 or 403 before the body is read.
pub struct Authorized<S>(pub Caller, pub PhantomData<S>);

impl<S: RequiredScope + Send + Sync> FromRequestParts<AppState> for Authorized<S> {
    type Rejection = ApiError;

    async fn from_request_parts(
        parts: &mut Parts,
        state: &AppState,
    ) -> Result<Self, Self::Rejection> {
        let caller = authenticate(parts, state).await?;
        if !caller.has(S::SCOPE) {
            return Err(ApiError::new(
                ErrorCode::InsufficientScope,
                format!("this API key lacks the `{}` scope", S::SCOPE.as_str()),
            ));
        }
        Ok(Authorized(caller, PhantomData))
    }
}

/// A key a layer before the handler already authenticated (`api::idempotency`), so the
/// extractor does not look it up again.
#[derive(Clone)]
pub struct Authenticated(pub Caller);

/// The bearer token of a request's `Authorization` header.
pub fn bearer(headers: &axum::http::HeaderMap) -> ApiResult<&str> {
    let header = headers.get(AUTHORIZATION).ok_or_else(|| {
        ApiError::new(
            ErrorCode::MissingApiKey,
            "send an API key as `Authorization: Bearer <key>`",
        )
    })?;
    header
        .to_str()
        .ok()
        .and_then(|h| {
            h.strip_prefix("Bearer ")
                .or_else(|| h.strip_prefix("bearer "))
        })
        .map(str::trim)
        .filter(|t| !t.is_empty() && t.len() <= 256)
        .ok_or_else(|| {
            ApiError::new(
                ErrorCode::InvalidApiKey,
                "the Authorization header is not `Bearer <key>`",
            )
        })
}

async fn authenticate(parts: &Parts, state: &AppState) -> ApiResult<Caller> {
    let caller = match parts.extensions.get::<Authenticated>() {
        Some(Authenticated(caller)) => caller.clone(),
        None => keys::authenticate(&state.app.db, bearer(&parts.headers)?)
            .await
            .map_err(|e| match e {
                Refusal::Store(e) => e.into(),
                refused => ApiError::new(ErrorCode::InvalidApiKey, refused.to_string()),
            })?,
    };
    if let Err(wait) = state.limiter.check(caller.key_id) {
        return Err(
            ApiError::new(ErrorCode::RateLimited, "too many requests for this API key")
                .retry_after(wait),
        );
    }
    Ok(caller)
}

/// A token bucket per key.
pub struct RateLimiter {
    per_second: f64,
    burst: f64,
    buckets: Mutex<HashMap<i64, (f64, Instant)>>,
}

impl RateLimiter {
    pub fn new(per_second: f64, burst: u32) -> Self {
        Self {
            per_second,
            burst: f64::from(burst.max(1)),
            buckets: Mutex::new(HashMap::new()),
        }
    }

    /// Takes a token, or says how many seconds until one is free.
    pub fn check(&self, key_id: i64) -> Result<(), u64> {
        if self.per_second <= 0.0 {
            return Ok(());
        }
        let now = Instant::now();
        let mut buckets = self.buckets.lock().unwrap_or_else(|e| e.into_inner());
        let (tokens, last) = buckets.entry(key_id).or_insert((self.burst, now));
        *tokens =
            (*tokens + now.duration_since(*last).as_secs_f64() * self.per_second).min(self.burst);
        *last = now;
        if *tokens >= 1.0 {
            *tokens -= 1.0;
            Ok(())
        } else {
            Err(((1.0 - *tokens) / self.per_second).ceil().max(1.0) as u64)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bucket_refuses_past_the_burst() {
        let limiter = RateLimiter::new(1.0, 3);
        assert!(limiter.check(1).is_ok());
        assert!(limiter.check(1).is_ok());
        assert!(limiter.check(1).is_ok());
        assert_eq!(limiter.check(1), Err(1));
        assert!(limiter.check(2).is_ok(), "buckets are per key");
    }
}
