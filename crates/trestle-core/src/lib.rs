//! What every layer of Trestle shares: masks and COCO files, defect chains, the classes that
//! are not defects, and the facts of the machine a bench names beside its timings. No I/O
//! beyond reading /proc, no database, no HTTP.

pub mod chains;
pub mod coco;
pub mod machine;
pub mod task_kind;

pub use task_kind::TaskKind;

/// Classes a model may detect that are not defects (rulers and structural elements): kept out
/// of matching and chains.
pub const NOT_DEFECTS: &[&str] = &["ruler", "gauge", "column"];
