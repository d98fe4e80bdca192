//! Who holds a task: `<host>:<pid>:<instance>-<worker>`, written as its lease owner. Many
//! processes, on one machine or many, may claim from one queue; at start-up a process
//! requeues only what nobody can still be running: tasks whose lease ran out, and tasks of a
//! process of this machine that is gone (so a service restarted after a crash picks its own
//! work up at once). Another machine's task, or a live process's, waits for its lease.

use crate::store::{tasks, Db, StoreError};

/// This process's owner prefix: host, pid and a random instance (a pid is reused).
pub fn process_owner() -> String {
    let instance = uuid::Uuid::new_v4().simple().to_string();
    format!("{}:{}:{}", host_name(), std::process::id(), &instance[..12])
}

fn host_name() -> String {
    let mut buf = [0u8; 256];
    // SAFETY: `buf` is writable for its length; gethostname NUL-terminates within it or fails.
    let ok = unsafe { libc::gethostname(buf.as_mut_ptr().cast(), buf.len()) } == 0;
    let name = if ok {
        let end = buf.iter().position(|&b| b == 0).unwrap_or(buf.len());
        String::from_utf8_lossy(&buf[..end]).into_owned()
    } else {
        String::new()
    };
    if name.is_empty() {
        "localhost".into()
    } else {
        name.replace(':', "_")
    }
}

/// Whether the process that wrote `owner` is surely gone, judged from `host` (this machine)
/// and `alive` (whether a pid of this machine runs). An owner in another form was written by
/// a single-process version of the service, which is gone if this one starts.
fn is_gone(owner: &str, host: &str, alive: impl Fn(u32) -> bool) -> bool {
    let mut parts = owner.splitn(3, ':');
    let (Some(on), Some(pid), Some(_)) = (parts.next(), parts.next(), parts.next()) else {
        return true;
    };
    let Ok(pid) = pid.parse::<u32>() else {
        return true;
    };
    on == host && (pid == std::process::id() || !alive(pid))
}

fn pid_runs(pid: u32) -> bool {
    let Ok(pid) = libc::pid_t::try_from(pid) else {
        return false;
    };
    // SAFETY: signal 0 sends nothing; it only asks whether the pid exists.
    let r = unsafe { libc::kill(pid, 0) };
    r == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}

/// At start-up: requeues tasks whose lease ran out and those of gone processes of this
/// machine. How many.
pub async fn recover_at_start(db: &Db) -> Result<u64, StoreError> {
    let host = host_name();
    let mut requeued = tasks::recover(db, None).await?;
    for owner in tasks::processing_owners(db).await? {
        if is_gone(&owner, &host, pid_runs) {
            requeued += tasks::recover(db, Some(&owner)).await?;
        }
    }
    Ok(requeued)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_a_gone_process_of_this_machine_loses_its_tasks_at_once() {
        let alive = |pid| pid == 4242;
        assert!(!is_gone("bridge-a:4242:0123456789ab-0", "bridge-a", alive));
        assert!(is_gone("bridge-a:4243:0123456789ab-1", "bridge-a", alive));
        // Another machine's: its lease decides.
        assert!(!is_gone("bridge-b:4243:0123456789ab-0", "bridge-a", alive));
        // What a single-process service wrote before owners named their process.
        assert!(is_gone("0123456789ab-0", "bridge-a", alive));
        let me = format!("bridge-a:{}:x-0", std::process::id());
        assert!(is_gone(&me, "bridge-a", |_| true));
        let owner = process_owner();
        assert!(owner.starts_with(&format!("{}:{}:", host_name(), std::process::id())));
        assert!(pid_runs(std::process::id()));
    }
}
