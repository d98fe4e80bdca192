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

mod dialect;

use std::path::Path;
use std::str::FromStr;
use std::time::Duration;

use futures_util::future::BoxFuture;
use futures_util::stream::BoxStream;
use futures_util::{StreamExt, TryStreamExt};
use sqlx::any::AnyTypeInfo;
use sqlx::any::{AnyConnectOptions, AnyPoolOptions, AnyQueryResult, AnyRow, AnyStatement};
use sqlx::{Any, AnyConnection, AnyPool, ConnectOptions, Transaction};

pub use dialect::Engine;
pub(crate) use dialect::Flag;
use dialect::Statement;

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
    pool: AnyPool,
    engine: Engine,
}

/// One unit of work on the repository: a write (`Db::write`) or a consistent read
/// (`Db::read`). Dropped without `commit`, it is rolled back.
#[derive(Debug)]
pub struct Tx {
    tx: Transaction<'static, Any>,
    engine: Engine,
}

/// What a store function that only reads runs on: `&Db` or `&mut Tx`, for the code above the
/// store that reads the same way in and out of a unit of work.
pub trait Conn<'c>: sqlx::Executor<'c, Database = Any> {}

impl<'c, T: sqlx::Executor<'c, Database = Any>> Conn<'c> for T {}

// A store function runs its queries on the repository itself (`&Db`, each query on a
// connection of its own) or on one open unit of work (`&mut Tx`): both are executors, for the
// store's functions only, since neither type shows its engine outside this module. The
// store's SQL is written once, in SQLite's dialect; each query passes through
// `dialect::Statement` on its way to the engine, which says it in PostgreSQL's where that is
// the engine, and which makes every boolean an integer, both ways, as SQLite keeps them.
/// Each executor method of `$ty` runs on `$target` (`$this` being the value itself).
macro_rules! executor_on {
    ($lt:lifetime, $ty:ty, $this:ident => ($engine:expr, $target:expr)) => {
        impl<$lt> sqlx::Executor<$lt> for $ty {
            type Database = Any;

            fn fetch_many<'e, 'q: 'e, E>(
                self,
                query: E,
            ) -> BoxStream<'e, Result<sqlx::Either<AnyQueryResult, AnyRow>, sqlx::Error>>
            where
                $lt: 'e,
                E: 'q + sqlx::Execute<'q, Any>,
            {
                let $this = self;
                let engine = $engine;
                match Statement::new(engine, query) {
                    Ok(statement) => $target
                        .fetch_many(statement)
                        .map_ok(|step| step.map_right(dialect::integer_booleans))
                        .boxed(),
                    Err(err) => futures_util::stream::once(async move { Err(err) }).boxed(),
                }
            }

            fn fetch_optional<'e, 'q: 'e, E>(
                self,
                query: E,
            ) -> BoxFuture<'e, Result<Option<AnyRow>, sqlx::Error>>
            where
                $lt: 'e,
                E: 'q + sqlx::Execute<'q, Any>,
            {
                let $this = self;
                let engine = $engine;
                match Statement::new(engine, query) {
                    Ok(statement) => {
                        let fetching = $target.fetch_optional(statement);
                        Box::pin(async move { Ok(fetching.await?.map(dialect::integer_booleans)) })
                    }
                    Err(err) => Box::pin(async move { Err(err) }),
                }
            }

            fn prepare_with<'e, 'q: 'e>(
                self,
                sql: &'q str,
                parameters: &'e [AnyTypeInfo],
            ) -> BoxFuture<'e, Result<AnyStatement<'q>, sqlx::Error>>
            where
                $lt: 'e,
            {
                let $this = self;
                let sql = dialect::say(sql, $engine);
                $target.prepare_with(sql, parameters)
            }

            fn describe<'e, 'q: 'e>(
                self,
                sql: &'q str,
            ) -> BoxFuture<'e, Result<sqlx::Describe<Any>, sqlx::Error>>
            where
                $lt: 'e,
            {
                let $this = self;
                let sql = dialect::say(sql, $engine);
                $target.describe(sql)
            }
        }
    };
}

executor_on!('p, &'_ Db, db => (db.engine, (&db.pool)));
executor_on!('c, &'c mut Tx, tx => (tx.engine, tx.conn()));

/// The key every write transaction on PostgreSQL holds (`pg_advisory_xact_lock`): writes take
/// turns there as they do on SQLite, which the queue's claims, the one-chains-task-per-asset
/// rule and the stable chain ids rely on; reads run beside them.
const WRITE_LOCK: i64 = 0x0074_7265_7374_6c65; // "trestle"

impl Db {
    /// Opens (creating if needed) the SQLite database at `db_path` and brings its schema up to
    /// date.
    pub async fn open(db_path: &Path) -> Result<Db, StoreError> {
        Db::connect(None, db_path).await
    }

    /// Opens the store `url` names (`postgres://user:password@host:port/database`), or the
    /// SQLite file `db_path` when there is none, and brings its schema up to date. Many
    /// processes, on many machines, may share one PostgreSQL database.
    pub async fn connect(url: Option<&str>, db_path: &Path) -> Result<Db, StoreError> {
        sqlx::any::install_default_drivers();
        let (engine, url) = match url {
            None => (
                Engine::Sqlite,
                format!("sqlite://{}?mode=rwc", db_path.display()),
            ),
            Some(url) => (Engine::from_url(url)?, url.to_string()),
        };
        let options = AnyConnectOptions::from_str(&url)?.disable_statement_logging();
        let pool = AnyPoolOptions::new()
            .max_connections(match engine {
                Engine::Sqlite => 8,
                Engine::Postgres => 16,
            })
            .acquire_timeout(Duration::from_secs(15))
            .after_connect(move |conn, _| Box::pin(async move { set_up(conn, engine).await }))
            .connect_with(options)
            .await?;
        match engine {
            Engine::Sqlite => sqlx::migrate!("./migrations").run(&pool).await?,
            Engine::Postgres => sqlx::migrate!("./migrations/postgres").run(&pool).await?,
        }
        Ok(Db { pool, engine })
    }

    /// The engine underneath.
    pub fn engine(&self) -> Engine {
        self.engine
    }

    /// A write: it takes the write lock up front, so it never fails half-way on a lock
    /// upgrade (SQLite's `BEGIN IMMEDIATE`; on PostgreSQL the store's advisory lock).
    pub async fn write(&self) -> Result<Tx, StoreError> {
        match self.engine {
            Engine::Sqlite => Ok(Tx {
                tx: self.pool.begin_with("BEGIN IMMEDIATE").await?,
                engine: self.engine,
            }),
            Engine::Postgres => {
                let mut tx = Tx {
                    tx: self.pool.begin().await?,
                    engine: self.engine,
                };
                sqlx::query("SELECT pg_advisory_xact_lock(?)")
                    .bind(WRITE_LOCK)
                    .execute(&mut tx)
                    .await?;
                Ok(tx)
            }
        }
    }

    /// A read that sees one state of the database throughout, and blocks no writer.
    pub async fn read(&self) -> Result<Tx, StoreError> {
        match self.engine {
            Engine::Sqlite => Ok(Tx {
                tx: self.pool.begin().await?,
                engine: self.engine,
            }),
            Engine::Postgres => Ok(Tx {
                tx: self
                    .pool
                    .begin_with("BEGIN ISOLATION LEVEL REPEATABLE READ")
                    .await?,
                engine: self.engine,
            }),
        }
    }

    /// Whether the database answers a query.
    pub async fn ping(&self) -> Result<(), StoreError> {
        sqlx::query_scalar::<_, i64>("SELECT 1")
            .fetch_one(self)
            .await?;
        Ok(())
    }

    /// "ok" when the database is sound: SQLite's `PRAGMA integrity_check`; on PostgreSQL,
    /// which checks its own pages, that it answers.
    pub async fn integrity_check(&self) -> Result<String, StoreError> {
        match self.engine {
            Engine::Sqlite => Ok(sqlx::query_scalar("PRAGMA integrity_check")
                .fetch_one(self)
                .await?),
            Engine::Postgres => self.ping().await.map(|()| "ok".to_string()),
        }
    }

    /// Waits for every connection to be returned, then closes them.
    pub async fn close(&self) {
        self.pool.close().await;
    }

    /// The pool underneath, for the tests that read rows the API does not show (in SQLite's
    /// dialect, as the store writes its SQL). The service never calls it
    /// (tests/integration/house checks that nothing outside the store names sqlx).
    #[doc(hidden)]
    pub fn sqlite(&self) -> &Db {
        self
    }
}

/// Each new connection's settings: SQLite's journal, durability, foreign keys and lock wait;
/// PostgreSQL's time zone and text as the store compares it.
async fn set_up(conn: &mut AnyConnection, engine: Engine) -> Result<(), sqlx::Error> {
    use sqlx::Executor;
    let statements: &[&str] = match engine {
        Engine::Sqlite => &[
            "PRAGMA journal_mode = WAL",
            "PRAGMA synchronous = NORMAL",
            "PRAGMA foreign_keys = ON",
            "PRAGMA busy_timeout = 10000",
        ],
        Engine::Postgres => &["SET TIME ZONE 'UTC'"],
    };
    for statement in statements {
        conn.execute(*statement).await?;
    }
    Ok(())
}

impl Tx {
    pub async fn commit(self) -> Result<(), StoreError> {
        Ok(self.tx.commit().await?)
    }

    pub async fn rollback(self) -> Result<(), StoreError> {
        Ok(self.tx.rollback().await?)
    }

    fn conn(&mut self) -> &mut AnyConnection {
        &mut self.tx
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
