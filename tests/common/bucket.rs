//! An S3-compatible server for the bucket tests: moto's (PyPI `moto[server]`, installed by
//! `scripts/bootstrap --test` into .deps/moto), a real HTTP server on 127.0.0.1.

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use super::repo;

pub struct S3Server {
    child: Child,
    pub endpoint: String,
}

/// Credentials moto takes (it checks none): set for the service and the tests alike.
pub const S3_ENV: [(&str, &str); 3] = [
    ("AWS_ACCESS_KEY_ID", "trestle-test"),
    ("AWS_SECRET_ACCESS_KEY", "trestle-test-secret"),
    ("AWS_REGION", "us-east-1"),
];

impl S3Server {
    /// None, with the reason printed, where moto is not installed.
    pub fn start() -> Option<S3Server> {
        let moto = repo().join(".deps/moto/bin/moto_server");
        if !moto.exists() {
            eprintln!(
                "skipping: moto is absent from .deps/moto (scripts/bootstrap --test installs it)"
            );
            return None;
        }
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let child = Command::new(moto)
            .args(["-H", "127.0.0.1", "-p", &port.to_string()])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("start moto_server");
        let server = S3Server {
            child,
            endpoint: format!("http://127.0.0.1:{port}"),
        };
        let start = Instant::now();
        while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
            assert!(
                start.elapsed() < Duration::from_secs(60),
                "moto did not start"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
        Some(server)
    }

    /// Creates `bucket`, from code that cannot wait on a future.
    pub fn create_bucket_blocking(&self, bucket: &str) {
        use std::io::{Read, Write};
        let host = self.endpoint.trim_start_matches("http://");
        let mut stream = std::net::TcpStream::connect(host).unwrap();
        write!(
            stream,
            "PUT /{bucket} HTTP/1.1\r\nHost: {host}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
        )
        .unwrap();
        let mut answer = String::new();
        stream.read_to_string(&mut answer).unwrap();
        assert!(
            answer.starts_with("HTTP/1.1 200"),
            "create bucket: {answer}"
        );
    }

    /// Stops the server (it is also stopped when dropped).
    pub fn kill(&self) {
        // SAFETY: a signal to the child this value started.
        unsafe { libc::kill(self.child.id() as i32, libc::SIGKILL) };
    }

    /// Creates `bucket` and answers its `blobs.url` under `prefix`.
    pub async fn bucket(&self, bucket: &str, prefix: &str) -> String {
        let made = reqwest::Client::new()
            .put(format!("{}/{bucket}", self.endpoint))
            .send()
            .await
            .unwrap();
        assert!(
            made.status().is_success(),
            "create bucket: {}",
            made.status()
        );
        format!(
            "s3://{bucket}/{prefix}?endpoint={}&region=us-east-1",
            self.endpoint
        )
    }

    /// Keeps every version of `bucket`'s objects (as compose.yaml's bucket service does, for
    /// backups).
    pub async fn enable_versioning(&self, bucket: &str) {
        let url = format!("{}/{bucket}?versioning", self.endpoint);
        let client = reqwest::Client::new();
        let put = client
            .put(&url)
            .body(
                r#"<VersioningConfiguration xmlns="http://s3.amazonaws.com/doc/2006-03-01/"><Status>Enabled</Status></VersioningConfiguration>"#,
            )
            .send()
            .await
            .unwrap();
        assert!(put.status().is_success(), "versioning: {}", put.status());
        let state = client.get(&url).send().await.unwrap().text().await.unwrap();
        assert!(state.contains("<Status>Enabled</Status>"), "{state}");
    }

    /// The keys stored under `prefix` in `bucket`.
    pub async fn keys(&self, bucket: &str, prefix: &str) -> Vec<String> {
        let xml = reqwest::Client::new()
            .get(format!(
                "{}/{bucket}?list-type=2&prefix={prefix}",
                self.endpoint
            ))
            .send()
            .await
            .unwrap()
            .text()
            .await
            .unwrap();
        xml.split("<Key>")
            .skip(1)
            .filter_map(|s| s.split("</Key>").next())
            .map(str::to_string)
            .collect()
    }

    /// Overwrites the object at `key` (damage, for the tests that catch it).
    pub async fn put(&self, bucket: &str, key: &str, bytes: Vec<u8>) {
        let put = reqwest::Client::new()
            .put(format!("{}/{bucket}/{key}", self.endpoint))
            .body(bytes)
            .send()
            .await
            .unwrap();
        assert!(put.status().is_success(), "put {key}: {}", put.status());
    }
}

impl Drop for S3Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
