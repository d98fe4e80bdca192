//! The machine a service or a bench runs on.

/// The cores this process may use (2 where Linux does not say).
pub fn cores() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(2)
}

/// The CPU's model name and its widest matrix or vector unit (AMX, AVX-512, AVX2; Linux:
/// /proc/cpuinfo), for the benches to name beside their timings.
pub fn cpu_model() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let field = |name: &str| {
        info.lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.split_once(':'))
            .map(|(_, v)| v.trim().to_string())
    };
    let name = field("model name").unwrap_or_else(|| "unknown CPU".into());
    let flags = field("flags").unwrap_or_default();
    let has = |f: &str| flags.split_whitespace().any(|x| x == f);
    let unit = if has("amx_tile") {
        " (AMX)"
    } else if has("avx512f") {
        " (AVX-512)"
    } else if has("avx2") {
        " (AVX2)"
    } else {
        ""
    };
    format!("{name}{unit}")
}
