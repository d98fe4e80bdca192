//! API keys: who may do what. A key is a random secret shown once; only its SHA-256 hash is
//! stored. A key holds scopes and may be restricted to some assets; a key with `keys.admin`
//! creates keys with no more than it holds itself, and manages only keys within its own assets.
//! No HTTP here: the handlers parse, call these, and map `KeyError` to a response.

use rand::RngCore;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use utoipa::ToSchema;

use crate::store::keys::{self as stored, ApiKey, NewKey};
use crate::store::{assets, now_ms, Db, StoreError};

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

/// The key behind a request, once authenticated.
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

    /// A restricted admin manages only keys within its own assets.
    pub fn manages(&self, key: &ApiKey) -> bool {
        match (&self.assets, key.asset_list()) {
            (None, _) => true,
            (Some(_), None) => false,
            (Some(mine), Some(theirs)) => theirs.iter().all(|a| mine.contains(a)),
        }
    }
}

/// Why a key was not created, found or revoked; nothing was stored.
#[derive(Debug, thiserror::Error)]
pub enum KeyError {
    #[error("{0}")]
    InvalidParameter(String),
    /// The key would grant a scope its creator lacks.
    #[error("{0}")]
    InsufficientScope(String),
    /// A restricted creator asked for a key that is not restricted to its assets.
    #[error("{0}")]
    AssetRestricted(String),
    #[error("asset {0} does not exist")]
    AssetNotFound(i64),
    /// No such key, or not one the caller manages.
    #[error("API key {0} does not exist")]
    NotFound(i64),
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// Why a presented secret does not authenticate.
#[derive(Debug, thiserror::Error)]
pub enum Refusal {
    #[error("the API key is not valid")]
    Unknown,
    #[error("the API key was revoked")]
    Revoked,
    #[error("the API key has expired")]
    Expired,
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// A key to create, as asked.
pub struct KeyRequest {
    pub name: String,
    pub scopes: Vec<Scope>,
    pub asset_ids: Option<Vec<i64>>,
    /// Milliseconds since the epoch.
    pub expires_at: Option<i64>,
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

/// The key a secret belongs to, if it is live: not revoked, not expired.
pub async fn authenticate(db: &Db, secret: &str) -> Result<Caller, Refusal> {
    let key = stored::find_by_hash(db, &hash_key(secret))
        .await?
        .ok_or(Refusal::Unknown)?;
    live(key)
}

/// The key of this id as a caller, if it is still live: what a webhook it registered hears.
pub async fn live_by_id(db: &Db, key_id: i64) -> Result<Caller, Refusal> {
    live(stored::get(db, key_id).await?.ok_or(Refusal::Unknown)?)
}

fn live(key: ApiKey) -> Result<Caller, Refusal> {
    if key.revoked_at.is_some() {
        return Err(Refusal::Revoked);
    }
    if key.expires_at.is_some_and(|t| t <= now_ms()) {
        return Err(Refusal::Expired);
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

/// Creates a key for `by`: its secret (shown this once) and the stored key.
pub async fn create(db: &Db, by: &Caller, ask: KeyRequest) -> Result<(String, ApiKey), KeyError> {
    if ask.scopes.is_empty() {
        return Err(KeyError::InvalidParameter(
            "`scopes` must name at least one scope".into(),
        ));
    }
    if let Some(scope) = ask.scopes.iter().find(|s| !by.has(**s)) {
        return Err(KeyError::InsufficientScope(format!(
            "a key cannot grant `{}`, which it lacks itself",
            scope.as_str()
        )));
    }
    if ask.expires_at.is_some_and(|t| t <= now_ms()) {
        return Err(KeyError::InvalidParameter(
            "`expires_at` is in the past".into(),
        ));
    }
    let asset_ids = match (&by.assets, ask.asset_ids) {
        (Some(_), None) => {
            return Err(KeyError::AssetRestricted(
                "a restricted key can only create keys restricted to its assets".into(),
            ));
        }
        (_, Some(ids)) if ids.is_empty() || ids.len() > 1000 => {
            return Err(KeyError::InvalidParameter(
                "`asset_ids` must list 1 to 1000 assets".into(),
            ));
        }
        (_, Some(mut ids)) => {
            ids.sort_unstable();
            ids.dedup();
            for id in &ids {
                if !by.can_see(*id) || assets::get(db, *id).await?.is_none() {
                    return Err(KeyError::AssetNotFound(*id));
                }
            }
            Some(ids)
        }
        (None, None) => None,
    };
    let scopes: Vec<String> = ask.scopes.iter().map(|s| s.as_str().to_string()).collect();
    let mut tx = db.write().await?;
    let (secret, key) = insert(
        &mut tx,
        &ask.name,
        &scopes,
        asset_ids.as_deref(),
        ask.expires_at,
    )
    .await?;
    tx.commit().await?;
    Ok((secret, key))
}

/// The keys `by` manages.
pub async fn managed(db: &Db, by: &Caller) -> Result<Vec<ApiKey>, KeyError> {
    Ok(stored::list(db)
        .await?
        .into_iter()
        .filter(|k| by.manages(k))
        .collect())
}

/// Revokes a key `by` manages: it no longer authenticates.
pub async fn revoke(db: &Db, by: &Caller, id: i64) -> Result<(), KeyError> {
    let key = stored::get(db, id).await?.ok_or(KeyError::NotFound(id))?;
    if !by.manages(&key) {
        return Err(KeyError::NotFound(id));
    }
    let mut tx = db.write().await?;
    stored::revoke(&mut tx, id).await?;
    tx.commit().await?;
    Ok(())
}

/// On the first start (no key stored), an admin key with every scope, in `tx`: its secret.
pub async fn first_admin(tx: &mut crate::store::Tx) -> Result<Option<String>, StoreError> {
    if stored::count(&mut *tx).await? > 0 {
        return Ok(None);
    }
    let scopes = vec![Scope::All.as_str().to_string()];
    let (secret, _) = insert(tx, "admin", &scopes, None, None).await?;
    Ok(Some(secret))
}

async fn insert(
    tx: &mut crate::store::Tx,
    name: &str,
    scopes: &[String],
    asset_ids: Option<&[i64]>,
    expires_at: Option<i64>,
) -> Result<(String, ApiKey), StoreError> {
    let secret = generate_key();
    let key = stored::create(
        tx,
        &NewKey {
            name,
            prefix: &key_prefix(&secret),
            key_hash: &hash_key(&secret),
            scopes,
            asset_ids,
            expires_at,
        },
    )
    .await?;
    Ok((secret, key))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scopes_round_trip() {
        for s in Scope::ALL {
            assert_eq!(Scope::parse(s.as_str()), Some(*s));
        }
    }

    #[test]
    fn a_restricted_admin_manages_only_keys_within_its_assets() {
        let by = Caller {
            key_id: 1,
            scopes: vec![Scope::KeysAdmin],
            assets: Some(vec![1, 2]),
        };
        let key = |assets: Option<&str>| ApiKey {
            id: 2,
            name: "k".into(),
            prefix: "trk_".into(),
            key_hash: String::new(),
            scopes: "[]".into(),
            asset_ids: assets.map(str::to_string),
            created_at: 0,
            expires_at: None,
            revoked_at: None,
        };
        assert!(by.manages(&key(Some("[1]"))));
        assert!(by.manages(&key(Some("[1,2]"))));
        assert!(!by.manages(&key(Some("[1,3]"))));
        assert!(!by.manages(&key(None)), "an unrestricted key is beyond it");
    }
}
