//! Failure points for the crash tests: named places where a debug or test build can be told
//! to crash, panic or fail, so that recovery from exactly that moment is tested.
//!
//! They are compiled into builds with debug assertions (`cargo build`, `cargo test`) and into
//! nothing else: in a release build [`hit`] is an empty inline function.
//! The `FAILPOINTS` environment variable arms them (not `TRESTLE_*`: the config refuses
//! unknown keys), as `name=action` pairs separated by `;`. An action is one of:
//! - `exit`: the process ends at once with status [`EXIT_CODE`]. Nothing is flushed or
//!   dropped, as in a power cut or `kill -9`;
//! - `panic`: the calling thread panics;
//! - `error`: the caller gets an error and handles it as it handles a real one;
//! - `sleepMS`: the calling thread sleeps MS milliseconds, then goes on (a slow moment).
//!
//! `N*action` fires on the first N hits only. For example,
//! `FAILPOINTS='task.before_commit=1*exit'`.

/// After an upload's blobs are renamed into place, before their rows are committed.
pub const BLOB_AFTER_RENAME: &str = "blob.after_rename";
/// In a task's final transaction, after its result and status are written, before the commit.
pub const TASK_BEFORE_COMMIT: &str = "task.before_commit";
/// Inside a worker, at the start of a task handler's run.
pub const TASK_RUN: &str = "task.run";
/// Inside a job on the bounded CPU pool (features, detection, descriptors, pictures).
pub const CPU_JOB: &str = "cpu.job";
/// During an index save: the features file is written, the index rows are not yet.
pub const INDEX_AFTER_FEATURES: &str = "index.after_features";

/// In a close_graph task, inside its read transaction, before it plans the next pairs.
pub const CLOSE_GRAPH_PLANNING: &str = "close_graph.planning";

/// Every failure point, for the parser's check and the docs.
pub const ALL: &[&str] = &[
    BLOB_AFTER_RENAME,
    TASK_BEFORE_COMMIT,
    TASK_RUN,
    CPU_JOB,
    INDEX_AFTER_FEATURES,
    CLOSE_GRAPH_PLANNING,
];

/// The status an `exit` action ends the process with.
pub const EXIT_CODE: i32 = 86;

/// An `error` action fired.
#[derive(Debug, thiserror::Error)]
#[error("failure point {0} fired")]
pub struct Injected(pub &'static str);

impl From<Injected> for std::io::Error {
    fn from(e: Injected) -> Self {
        std::io::Error::other(e)
    }
}

#[cfg(debug_assertions)]
pub fn hit(name: &'static str) -> Result<(), Injected> {
    armed::hit(name)
}

#[cfg(not(debug_assertions))]
#[inline(always)]
pub fn hit(_name: &'static str) -> Result<(), Injected> {
    Ok(())
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Action {
    Exit,
    Panic,
    Error,
    Sleep(u64),
}

#[cfg_attr(not(debug_assertions), allow(dead_code))]
#[derive(Debug, Clone, PartialEq, Eq)]
struct Point {
    action: Action,
    /// Hits left that fire; None: every hit.
    remaining: Option<u32>,
}

/// Parses `FAILPOINTS`; an unknown name or action is an error, so a typo cannot silently
/// disarm a test.
fn parse(spec: &str) -> Result<Vec<(&'static str, Point)>, String> {
    let mut points = vec![];
    for item in spec.split(';').map(str::trim).filter(|s| !s.is_empty()) {
        let (name, action) = item
            .split_once('=')
            .ok_or_else(|| format!("`{item}` is not name=action"))?;
        let name = ALL
            .iter()
            .find(|n| **n == name.trim())
            .ok_or_else(|| format!("unknown failure point `{name}`; known: {}", ALL.join(", ")))?;
        let (remaining, action) = match action.split_once('*') {
            Some((n, a)) => (
                Some(
                    n.trim()
                        .parse::<u32>()
                        .map_err(|_| format!("bad count in `{item}`"))?,
                ),
                a,
            ),
            None => (None, action),
        };
        let action = match action.trim() {
            "exit" => Action::Exit,
            "panic" => Action::Panic,
            "error" => Action::Error,
            other => match other.trim().strip_prefix("sleep").map(str::parse::<u64>) {
                Some(Ok(ms)) => Action::Sleep(ms),
                _ => {
                    return Err(format!(
                        "unknown action `{other}` (exit, panic, error or sleepMS)"
                    ))
                }
            },
        };
        points.push((*name, Point { action, remaining }));
    }
    Ok(points)
}

#[cfg(debug_assertions)]
mod armed {
    use std::collections::HashMap;
    use std::sync::{Mutex, OnceLock};

    use super::{parse, Action, Injected, Point, EXIT_CODE};

    fn points() -> &'static Mutex<HashMap<&'static str, Point>> {
        static POINTS: OnceLock<Mutex<HashMap<&'static str, Point>>> = OnceLock::new();
        POINTS.get_or_init(|| {
            let spec = std::env::var("FAILPOINTS").unwrap_or_default();
            let parsed = parse(&spec).unwrap_or_else(|e| panic!("FAILPOINTS: {e}"));
            Mutex::new(parsed.into_iter().collect())
        })
    }

    pub fn hit(name: &'static str) -> Result<(), Injected> {
        let action = {
            let mut points = points().lock().unwrap_or_else(|p| p.into_inner());
            let Some(point) = points.get_mut(name) else {
                return Ok(());
            };
            match &mut point.remaining {
                Some(0) => return Ok(()),
                Some(n) => *n -= 1,
                None => {}
            }
            point.action
        };
        match action {
            Action::Exit => {
                eprintln!("failure point {name}: exit");
                // SAFETY: _exit ends the process without running anything else, which is the point.
                unsafe { libc::_exit(EXIT_CODE) }
            }
            Action::Panic => panic!("failure point {name} fired"),
            Action::Error => Err(Injected(name)),
            Action::Sleep(ms) => {
                std::thread::sleep(std::time::Duration::from_millis(ms));
                Ok(())
            }
        }
    }
}

/// Refuses a malformed `FAILPOINTS` at start-up, so a bad one stops the server instead of a
/// task (debug builds; release builds have no failure points to arm).
pub fn validate() -> Result<(), String> {
    if cfg!(debug_assertions) {
        parse(&std::env::var("FAILPOINTS").unwrap_or_default()).map(|_| ())
    } else {
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_names_counts_and_actions() {
        let p = parse("task.run=2*panic; blob.after_rename=exit;").unwrap();
        assert_eq!(
            p,
            vec![
                (
                    TASK_RUN,
                    Point {
                        action: Action::Panic,
                        remaining: Some(2)
                    }
                ),
                (
                    BLOB_AFTER_RENAME,
                    Point {
                        action: Action::Exit,
                        remaining: None
                    }
                ),
            ]
        );
        assert!(parse("").unwrap().is_empty());
        assert!(parse("task.rnu=exit")
            .unwrap_err()
            .contains("unknown failure point"));
        assert!(parse("task.run=explode")
            .unwrap_err()
            .contains("unknown action"));
        assert!(parse("task.run=x*exit").unwrap_err().contains("bad count"));
        assert_eq!(
            parse("close_graph.planning=1*sleep250").unwrap()[0].1,
            Point {
                action: Action::Sleep(250),
                remaining: Some(1)
            }
        );
        assert!(parse("task.run=sleepy")
            .unwrap_err()
            .contains("unknown action"));
        assert!(parse("task.run").unwrap_err().contains("name=action"));
    }

    #[test]
    fn an_unarmed_point_passes() {
        // The test process sets no FAILPOINTS.
        assert!(hit(INDEX_AFTER_FEATURES).is_ok());
    }
}
