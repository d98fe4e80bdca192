//! API keys: bearer authentication, scopes, asset restrictions and per-key rate limits.

use std::collections::HashMap;
use std::marker::PhantomData;
use std::sync::Mutex;
use std::time::Instant;

use axum::extract::FromRequestParts;
use axum::http::header::AUTHORIZATION;
use axum::http::request::Parts;
use rand::RngCore;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use utoipa::ToSchema;

use super::AppState;
use crate::error::{ApiError, ApiResult, ErrorCode};
use crate::store::{keys, now_ms};

macro_rules! scopes {
    ($( $variant:ident => $name:literal ),* $(,)?) => {
        /// What a key may do. `*` is every scope.
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
        pub enum Scope { $( #[serde(rename = $name)] #[schema(rename = $name)] $variant, )* }

        impl Scope {
            pub const ALL: &'static [Scope] = &[ $( Scope::$variant, )* ];
            pub fn as_str(self) -> &'static str {
                match self { $( Scope::$variant => $name, )* }
            }
            pub fn parse(s: &str) -> Option<Scope> {
                match s { $( $name => Some(Scope::$variant), )* _ => None }
            }
        }

        /// Type-level scopes, so a handler's signature states what it requires.
        pub mod scope {
            $( pub struct $variant; impl super::RequiredScope for $variant { const SCOPE: super::Scope = super::Scope::$variant; } )*
        }
    };
}

scopes! {
    AssetsRead => "assets.read",
    AssetsWrite => "assets.write",
    ImagesUpload => "images.upload",
    TasksRead => "tasks.read",
    TasksCancel => "tasks.cancel",
    KeysAdmin => "keys.admin",
    All => "*",
}

pub trait RequiredScope {
    const SCOPE: Scope;
}

/// The authenticated key behind a request.
#[derive(Debug, Clone)]
pub struct Caller {
    pub key_id: i64,
    pub scopes: Vec<Scope>,
    /// `None`: every asset; otherwise only these.
    pub assets: Option<Vec<i64>>,
}

impl Caller {
    pub fn has(&self, scope: Scope) -> bool {
        self.scopes.contains(&Scope::All) || self.scopes.contains(&scope)
    }

    pub fn allowed_assets(&self) -> Option<&[i64]> {
        self.assets.as_deref()
    }

    pub fn can_see(&self, asset_id: i64) -> bool {
        self.assets
            .as_ref()
            .is_none_or(|ids| ids.contains(&asset_id))
    }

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

pub fn hash_key(key: &str) -> String {
    hex::encode(Sha256::digest(key.as_bytes()))
}

/// A new random key: `trk_` and 64 hex digits (256 bits).
pub fn generate_key() -> String {
    let mut bytes = [0u8; 32];
    rand::thread_rng().fill_bytes(&mut bytes);
    format!("trk_{}", hex::encode(bytes))
}

pub fn key_prefix(key: &str) -> String {
    key.chars().take(12).collect()
}

async fn authenticate(parts: &Parts, state: &AppState) -> ApiResult<Caller> {
    let header = parts.headers.get(AUTHORIZATION).ok_or_else(|| {
        ApiError::new(
            ErrorCode::MissingApiKey,
            "send an API key as `Authorization: Bearer <key>`",
        )
    })?;
    let token = header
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
        })?;
    let invalid = || ApiError::new(ErrorCode::InvalidApiKey, "the API key is not valid");
    let key = keys::find_by_hash(&state.queue.db, &hash_key(token))
        .await?
        .ok_or_else(invalid)?;
    if key.revoked_at.is_some() {
        return Err(ApiError::new(
            ErrorCode::InvalidApiKey,
            "the API key was revoked",
        ));
    }
    if key.expires_at.is_some_and(|t| t <= now_ms()) {
        return Err(ApiError::new(
            ErrorCode::InvalidApiKey,
            "the API key has expired",
        ));
    }
    if let Err(wait) = state.limiter.check(key.id) {
        return Err(
            ApiError::new(ErrorCode::RateLimited, "too many requests for this API key")
                .retry_after(wait),
        );
    }
    Ok(Caller {
        key_id: key.id,
        scopes: key
            .scope_list()
            .iter()
            .filter_map(|s| Scope::parse(s))
            .collect(),
        assets: key.asset_list(),
    })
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

    #[test]
    fn scopes_round_trip() {
        for s in Scope::ALL {
            assert_eq!(Scope::parse(s.as_str()), Some(*s));
        }
    }
}
