//! The repository and the blob store: everything the service keeps. Nothing outside this
//! module names the database engine or where a file lies; the rest of the service sees `Db`
//! (the repository), `Tx` (one unit of work on it), `StoreError` and the blob store's handles.
//! SQLite (one file, WAL) is the default engine. No HTTP types here.

pub mod assets;
pub mod blobs;
pub mod chains;
pub mod detections;
pub mod events;
pub mod idempotency;
pub mod images;
pub mod keys;
pub mod matches;
pub mod surveys;
pub mod tasks;
pub mod uploads;
pub mod webhooks;

use std::path::Path;
use std::str::FromStr;
use std::time::Duration;

use futures_util::future::BoxFuture;
use futures_util::stream::BoxStream;
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use sqlx::sqlite::{SqliteQueryResult, SqliteRow, SqliteStatement, SqliteTypeInfo};
use sqlx::{Sqlite, SqliteConnection, SqlitePool, Transaction};

/// What can go wrong in the store, as the layers above decide on it.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// A row the operation needs is not there (a referenced asset, say).
    #[error("not found: {0}")]
    NotFound(String),
    /// The operation clashes with what is stored (a unique value taken).
    #[error("conflict: {0}")]
    Conflict(String),
    /// The database or the disk under it is full.
    #[error("out of storage: {0}")]
    Full(String),
    /// Anything else: the engine, the file system, a stored value that cannot be read.
    #[error("{0}")]
    Other(String),
}

impl From<sqlx::Error> for StoreError {
    fn from(err: sqlx::Error) -> Self {
        match &err {
            sqlx::Error::RowNotFound => StoreError::NotFound(err.to_string()),
            sqlx::Error::Database(db) if db.is_foreign_key_violation() => {
                StoreError::NotFound(db.message().to_string())
            }
            sqlx::Error::Database(db) if db.is_unique_violation() => {
                StoreError::Conflict(db.message().to_string())
            }
            sqlx::Error::Database(db) if db.message().contains("database or disk is full") => {
                StoreError::Full(db.message().to_string())
            }
            sqlx::Error::Io(io) if is_storage_full(io) => StoreError::Full(io.to_string()),
            _ => StoreError::Other(format!("database: {err}")),
        }
    }
}

impl From<sqlx::migrate::MigrateError> for StoreError {
    fn from(err: sqlx::migrate::MigrateError) -> Self {
        StoreError::Other(format!("migration: {err}"))
    }
}

impl From<std::io::Error> for StoreError {
    fn from(err: std::io::Error) -> Self {
        if is_storage_full(&err) {
            StoreError::Full(err.to_string())
        } else {
            StoreError::Other(format!("i/o: {err}"))
        }
    }
}

/// ENOSPC, however the platform reports it.
pub fn is_storage_full(err: &std::io::Error) -> bool {
    err.raw_os_error() == Some(28) || err.kind() == std::io::ErrorKind::StorageFull
}

/// The repository: the service's rows, behind the store's functions.
#[derive(Clone, Debug)]
pub struct Db {
    pool: SqlitePool,
}

/// One unit of work on the repository: a write (`Db::write`) or a consistent read
/// (`Db::read`). Dropped without `commit`, it is rolled back.
#[derive(Debug)]
pub struct Tx(Transaction<'static, Sqlite>);

/// What a store function that only reads runs on: `&Db` or `&mut Tx`, for the code above the
/// store that reads the same way in and out of a unit of work.
pub trait Conn<'c>: sqlx::Executor<'c, Database = Sqlite> {}

impl<'c, T: sqlx::Executor<'c, Database = Sqlite>> Conn<'c> for T {}

// A store function runs its queries on the repository itself (`&Db`, each query on a
// connection of its own) or on one open unit of work (`&mut Tx`): both are executors, for the
// store's functions only, since neither type shows its engine outside this module.
/// Each executor method of `$ty` runs on `$target` (`$this` being the value itself).
macro_rules! executor_on {
    ($lt:lifetime, $ty:ty, $this:ident => $target:expr) => {
        impl<$lt> sqlx::Executor<$lt> for $ty {
            type Database = Sqlite;

            fn fetch_many<'e, 'q: 'e, E>(
                self,
                query: E,
            ) -> BoxStream<'e, Result<sqlx::Either<SqliteQueryResult, SqliteRow>, sqlx::Error>>
            where
                $lt: 'e,
                E: 'q + sqlx::Execute<'q, Sqlite>,
            {
                let $this = self;
                $target.fetch_many(query)
            }

            fn fetch_optional<'e, 'q: 'e, E>(
                self,
                query: E,
            ) -> BoxFuture<'e, Result<Option<SqliteRow>, sqlx::Error>>
            where
                $lt: 'e,
                E: 'q + sqlx::Execute<'q, Sqlite>,
            {
                let $this = self;
                $target.fetch_optional(query)
            }

            fn prepare_with<'e, 'q: 'e>(
                self,
                sql: &'q str,
                parameters: &'e [SqliteTypeInfo],
            ) -> BoxFuture<'e, Result<SqliteStatement<'q>, sqlx::Error>>
            where
                $lt: 'e,
            {
                let $this = self;
                $target.prepare_with(sql, parameters)
            }

            fn describe<'e, 'q: 'e>(
                self,
                sql: &'q str,
            ) -> BoxFuture<'e, Result<sqlx::Describe<Sqlite>, sqlx::Error>>
            where
                $lt: 'e,
            {
                let $this = self;
                $target.describe(sql)
            }
        }
    };
}

executor_on!('p, &'_ Db, db => (&db.pool));
executor_on!('c, &'c mut Tx, tx => tx.conn());

impl Db {
    /// Opens (creating if needed) the database and brings its schema up to date.
    pub async fn open(db_path: &Path) -> Result<Db, StoreError> {
        let options = SqliteConnectOptions::from_str(&format!("sqlite://{}", db_path.display()))?
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Normal)
            .foreign_keys(true)
            .busy_timeout(Duration::from_secs(10));
        let pool = SqlitePoolOptions::new()
            .max_connections(8)
            .acquire_timeout(Duration::from_secs(15))
            .connect_with(options)
            .await?;
        sqlx::migrate!("./migrations").run(&pool).await?;
        Ok(Db { pool })
    }

    /// A write: it takes the write lock up front, so it never fails half-way on a lock
    /// upgrade.
    pub async fn write(&self) -> Result<Tx, StoreError> {
        Ok(Tx(self.pool.begin_with("BEGIN IMMEDIATE").await?))
    }

    /// A read that sees one state of the database throughout, and blocks no writer.
    pub async fn read(&self) -> Result<Tx, StoreError> {
        Ok(Tx(self.pool.begin().await?))
    }

    /// Whether the database answers a query.
    pub async fn ping(&self) -> Result<(), StoreError> {
        sqlx::query_scalar::<_, i64>("SELECT 1")
            .fetch_one(&self.pool)
            .await?;
        Ok(())
    }

    /// "ok" when the database file is sound (`PRAGMA integrity_check`).
    pub async fn integrity_check(&self) -> Result<String, StoreError> {
        Ok(sqlx::query_scalar("PRAGMA integrity_check")
            .fetch_one(&self.pool)
            .await?)
    }

    /// Waits for every connection to be returned, then closes them.
    pub async fn close(&self) {
        self.pool.close().await;
    }

    /// The SQLite pool underneath, for the tests that read rows the API does not show.
    /// The service never calls it (tests/integration/house checks that nothing outside the store names
    /// sqlx).
    #[doc(hidden)]
    pub fn sqlite(&self) -> &SqlitePool {
        &self.pool
    }
}

impl Tx {
    pub async fn commit(self) -> Result<(), StoreError> {
        Ok(self.0.commit().await?)
    }

    pub async fn rollback(self) -> Result<(), StoreError> {
        Ok(self.0.rollback().await?)
    }

    fn conn(&mut self) -> &mut SqliteConnection {
        &mut self.0
    }
}

pub fn now_ms() -> i64 {
    chrono::Utc::now().timestamp_millis()
}

/// `hours` in milliseconds, as the store keeps times (saturating).
pub fn hours_ms(hours: u64) -> i64 {
    i64::try_from(hours.saturating_mul(3_600_000)).unwrap_or(i64::MAX)
}

/// A page of a list: `limit` rows from `offset`, out of `total`; or, by cursor, the `limit`
/// rows that follow the row `after` (an id) in the list's order, wherever rows were added or
/// removed meanwhile.
#[derive(Debug, Clone, Copy)]
pub struct Page {
    pub limit: i64,
    pub offset: i64,
    pub after: Option<i64>,
}

impl Page {
    /// Every row of a list at once.
    pub const ALL: Page = Page {
        limit: i64::MAX,
        offset: 0,
        after: None,
    };
}
