//! Trestle's instruments, never linked into the server: the survey simulator, the paper's
//! metrics made exact (`eval`), and the benches and demo that run the service end to end.

pub mod bench;
pub mod eval;
pub mod simulate;
pub mod vocab;
