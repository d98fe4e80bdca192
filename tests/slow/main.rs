//! The slow suites, in a binary of their own: crash safety with the real binary under `kill -9`
//! (crash.rs) and the load harness (load.rs). Each of their tests holds
//! `one_at_a_time` for its whole run, and this binary runs after the others, so no
//! other test's servers share the cores with them (side by side on two cores they starve each
//! other: issue 24).

// The slow suites use a few of the shared helpers.
#[allow(dead_code, unused_imports)]
#[path = "../common/mod.rs"]
mod common;

mod crash;
mod load;

/// Held by each test of a slow suite (crash, load) for its whole run, so that the suite's tests
/// run one at a time, whatever `--test-threads` says: side by side on two cores, each one's
/// servers starve the others' (issue 24).
fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    static SUITE: std::sync::Mutex<()> = std::sync::Mutex::new(());
    // A test that failed while holding it poisons it; the next one still runs.
    SUITE
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// A photo unlike any other seed's: random 8 px blocks. The [`common::picture`] patterns of different
/// seeds are shifted copies of one another, so every pair of them verifies.
fn noise_jpeg(w: u32, h: u32, seed: u32) -> Vec<u8> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand::rngs::StdRng::seed_from_u64(u64::from(seed));
    let (bw, bh) = (w.div_ceil(8), h.div_ceil(8));
    let blocks: Vec<[u8; 3]> = (0..bw * bh).map(|_| rng.gen()).collect();
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb(blocks[((y / 8) * bw + x / 8) as usize])
    });
    let mut out = std::io::Cursor::new(Vec::new());
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 85)
        .encode_image(&img)
        .unwrap();
    out.into_inner()
}

impl common::Server {
    /// SIGTERM, and the exit status.
    fn terminate(&mut self) -> std::process::ExitStatus {
        unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        self.child.wait().unwrap()
    }
}
