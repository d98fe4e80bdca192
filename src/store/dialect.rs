//! The store's SQL is written once, in SQLite's dialect, and said in PostgreSQL's where that
//! is the engine. What differs is small and kept here: parameters (`?`, `?N` against `$N`),
//! JSON arrays read as rows (`json_each` against `json_array_elements_text`), table names
//! that PostgreSQL reserves (`overlaps`, quoted there) and booleans,
//! which SQLite keeps as integers: every boolean a query sends or a row brings back is an
//! integer here, on both engines, so a flag column reads the same everywhere. The rest of the
//! store's SQL keeps to what both engines say alike (upserts with `ON CONFLICT`, `CASE`
//! instead of two-argument `MAX`, `CAST` where a text value meets an integer).

use std::collections::HashMap;
use std::sync::{Mutex, OnceLock};

use sqlx::any::{AnyArguments, AnyRow, AnyTypeInfo, AnyTypeInfoKind};
use sqlx::error::BoxDynError;
use sqlx::{Any, Database, Decode, Type};
use sqlx_core::any::AnyValueKind;

use super::StoreError;

/// The database engine under the store.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Engine {
    /// One SQLite file in the data directory (the default).
    Sqlite,
    /// A PostgreSQL database that many processes and machines may share.
    Postgres,
}

impl Engine {
    /// The engine a `store.url` names.
    pub fn from_url(url: &str) -> Result<Engine, StoreError> {
        let scheme = url.split_once("://").map(|(scheme, _)| scheme);
        match scheme {
            Some("postgres" | "postgresql") => Ok(Engine::Postgres),
            Some("sqlite") => Ok(Engine::Sqlite),
            _ => Err(StoreError::Other(format!(
                "store.url must start with postgres:// or sqlite:// (got {:?})",
                url.split_once("://").map_or(url, |(scheme, _)| scheme)
            ))),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Engine::Sqlite => "sqlite",
            Engine::Postgres => "postgres",
        }
    }
}

/// `sql` as `engine` says it. PostgreSQL's wording of each statement is worked out once and
/// kept for the life of the process (the store's statements are a fixed set).
pub fn say(sql: &str, engine: Engine) -> &str {
    match engine {
        Engine::Sqlite => sql,
        Engine::Postgres => postgres(sql),
    }
}

fn postgres(sql: &str) -> &'static str {
    static SAID: OnceLock<Mutex<HashMap<String, &'static str>>> = OnceLock::new();
    let said = SAID.get_or_init(Default::default);
    let mut said = said.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    if let Some(found) = said.get(sql) {
        return found;
    }
    let worded: &'static str = Box::leak(to_postgres(sql).into_boxed_str());
    said.insert(sql.to_string(), worded);
    worded
}

/// SQLite's wording to PostgreSQL's: `?` and `?N` become `$N` (a bare `?` takes the number
/// after the largest so far, as SQLite numbers it) and `json_each(X)` reads the JSON array X
/// as text rows named `value`. Quoted text and identifiers are left as they are.
pub fn to_postgres(sql: &str) -> String {
    let numbered = number_parameters(sql);
    quote_reserved(&read_json_arrays(&numbered))
}

/// Table names that are reserved words in PostgreSQL, quoted there.
const RESERVED: &[&str] = &["overlaps"];

fn quote_reserved(sql: &str) -> String {
    let mut out = String::with_capacity(sql.len() + 8);
    let mut word = String::new();
    let mut quote: Option<char> = None;
    let flush = |word: &mut String, out: &mut String| {
        if RESERVED.contains(&word.as_str()) {
            out.push('"');
            out.push_str(word);
            out.push('"');
        } else {
            out.push_str(word);
        }
        word.clear();
    };
    for c in sql.chars() {
        if let Some(q) = quote {
            out.push(c);
            if c == q {
                quote = None;
            }
        } else if c.is_ascii_alphanumeric() || c == '_' {
            word.push(c);
        } else {
            flush(&mut word, &mut out);
            if c == '\'' || c == '"' {
                quote = Some(c);
            }
            out.push(c);
        }
    }
    flush(&mut word, &mut out);
    out
}

fn number_parameters(sql: &str) -> String {
    let mut out = String::with_capacity(sql.len() + 16);
    let mut chars = sql.chars().peekable();
    let mut largest = 0u32;
    let mut quote: Option<char> = None;
    while let Some(c) = chars.next() {
        if let Some(q) = quote {
            out.push(c);
            if c == q {
                quote = None;
            }
            continue;
        }
        match c {
            '\'' | '"' => {
                quote = Some(c);
                out.push(c);
            }
            '?' => {
                let mut digits = String::new();
                while let Some(d) = chars.peek().copied().filter(char::is_ascii_digit) {
                    digits.push(d);
                    chars.next();
                }
                let n = if digits.is_empty() {
                    largest + 1
                } else {
                    digits.parse().unwrap_or(largest + 1)
                };
                largest = largest.max(n);
                out.push('$');
                out.push_str(&n.to_string());
            }
            _ => out.push(c),
        }
    }
    out
}

fn read_json_arrays(sql: &str) -> String {
    const FROM: &str = "json_each(";
    let mut out = String::with_capacity(sql.len() + 32);
    let mut rest = sql;
    while let Some(at) = rest.find(FROM) {
        out.push_str(&rest[..at]);
        let after = &rest[at + FROM.len()..];
        let Some(close) = closing_paren(after) else {
            out.push_str(&rest[at..]);
            return out;
        };
        out.push_str("json_array_elements_text(CAST(");
        out.push_str(&after[..close]);
        out.push_str(" AS json)) AS json_each(value)");
        rest = &after[close + 1..];
    }
    out.push_str(rest);
    out
}

/// Where the parenthesis opened just before `s` closes.
fn closing_paren(s: &str) -> Option<usize> {
    let mut depth = 0usize;
    for (i, c) in s.char_indices() {
        match c {
            '(' => depth += 1,
            ')' if depth == 0 => return Some(i),
            ')' => depth -= 1,
            _ => {}
        }
    }
    None
}

/// One query on its way to the engine: its SQL in the engine's words, its booleans sent as
/// integers.
pub struct Statement<'q> {
    sql: &'q str,
    arguments: Option<AnyArguments<'q>>,
    persistent: bool,
}

impl<'q> Statement<'q> {
    pub fn new<E: sqlx::Execute<'q, Any>>(
        engine: Engine,
        mut query: E,
    ) -> Result<Statement<'q>, sqlx::Error> {
        let sql = say(query.sql(), engine);
        let mut arguments = query.take_arguments().map_err(sqlx::Error::Encode)?;
        if let Some(arguments) = arguments.as_mut() {
            for value in &mut arguments.values.0 {
                if let AnyValueKind::Bool(b) = value {
                    *value = AnyValueKind::BigInt(i64::from(*b));
                }
            }
        }
        Ok(Statement {
            sql,
            arguments,
            persistent: query.persistent(),
        })
    }
}

impl<'q> sqlx::Execute<'q, Any> for Statement<'q> {
    fn sql(&self) -> &'q str {
        self.sql
    }

    fn statement(&self) -> Option<&<Any as Database>::Statement<'q>> {
        None
    }

    fn take_arguments(&mut self) -> Result<Option<AnyArguments<'q>>, BoxDynError> {
        Ok(self.arguments.take())
    }

    fn persistent(&self) -> bool {
        self.persistent
    }
}

/// A row with its booleans (PostgreSQL's `EXISTS`, comparisons) as the integers SQLite gives.
pub fn integer_booleans(mut row: AnyRow) -> AnyRow {
    for value in &mut row.values {
        if let AnyValueKind::Bool(b) = value.kind {
            value.kind = AnyValueKind::BigInt(i64::from(b));
        }
    }
    row
}

/// A flag column (0 or 1) read as a `bool`.
#[derive(Debug, Clone, Copy)]
pub struct Flag(pub bool);

impl From<Flag> for bool {
    fn from(flag: Flag) -> bool {
        flag.0
    }
}

impl Type<Any> for Flag {
    fn type_info() -> AnyTypeInfo {
        <i64 as Type<Any>>::type_info()
    }

    fn compatible(ty: &AnyTypeInfo) -> bool {
        ty.kind().is_integer() || ty.kind() == AnyTypeInfoKind::Bool
    }
}

impl<'r> Decode<'r, Any> for Flag {
    fn decode(value: <Any as Database>::ValueRef<'r>) -> Result<Self, BoxDynError> {
        Ok(Flag(<i64 as Decode<Any>>::decode(value)? != 0))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parameters_are_numbered_as_sqlite_numbers_them() {
        assert_eq!(
            to_postgres("SELECT * FROM t WHERE a = ? AND b = ? AND c = 'x?y'"),
            "SELECT * FROM t WHERE a = $1 AND b = $2 AND c = 'x?y'"
        );
        assert_eq!(
            to_postgres("WHERE (?1 IS NULL OR id = ?1) AND x = ?2 AND y = ?"),
            "WHERE ($1 IS NULL OR id = $1) AND x = $2 AND y = $3"
        );
        assert_eq!(to_postgres("LIMIT ?3 OFFSET ?"), "LIMIT $3 OFFSET $4");
    }

    #[test]
    fn json_arrays_are_read_as_text_rows() {
        assert_eq!(
            to_postgres("id IN (SELECT CAST(value AS INTEGER) FROM json_each(?2))"),
            "id IN (SELECT CAST(value AS INTEGER) FROM json_array_elements_text(CAST($2 AS json)) AS json_each(value))"
        );
        assert_eq!(
            to_postgres("kind IN (SELECT value FROM json_each(?)) AND x = ?"),
            "kind IN (SELECT value FROM json_array_elements_text(CAST($1 AS json)) AS json_each(value)) AND x = $2"
        );
    }

    #[test]
    fn reserved_table_names_are_quoted() {
        assert_eq!(
            to_postgres(
                "SELECT overlaps.s FROM overlaps WHERE model = 'overlaps' AND s_overlaps = 1"
            ),
            "SELECT \"overlaps\".s FROM \"overlaps\" WHERE model = 'overlaps' AND s_overlaps = 1"
        );
    }

    #[test]
    fn a_store_url_names_its_engine() {
        assert_eq!(
            Engine::from_url("postgres://u@h/db").unwrap(),
            Engine::Postgres
        );
        assert_eq!(
            Engine::from_url("postgresql://u@h/db").unwrap(),
            Engine::Postgres
        );
        assert!(Engine::from_url("mysql://u@h/db").is_err());
        assert!(Engine::from_url("/var/lib/trestle.db").is_err());
    }
}
