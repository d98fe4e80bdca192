//! Shared test helpers: an in-process app driven with `oneshot`, a real server process, and
//! image makers (clean, broken and hostile).

use std::path::Path;

mod app;
mod bucket;
mod compose;
mod images;
mod postgres;
mod server;
mod survey;
mod wait;

pub use app::*;
pub use bucket::*;
pub use compose::*;
pub use images::*;
pub use postgres::*;
pub use server::*;
pub use survey::*;
pub use wait::*;

pub fn files_under(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut out = vec![];
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            if e.file_type().unwrap().is_dir() {
                stack.push(e.path());
            } else {
                out.push(e.path());
            }
        }
    }
    out
}
