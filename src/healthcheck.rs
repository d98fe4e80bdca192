//! `trestle healthcheck`: asks a running service's `GET /healthz` over plain TCP and exits 0
//! only on a 200, so a container needs no shell, curl or wget to check itself.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream, ToSocketAddrs};
use std::time::Duration;

/// Where to ask: the address the service listens on, with an unspecified address (0.0.0.0,
/// [::]) asked on loopback.
pub fn target(listen: &str) -> anyhow::Result<SocketAddr> {
    let mut addr = listen
        .to_socket_addrs()?
        .next()
        .ok_or_else(|| anyhow::anyhow!("`{listen}` names no address"))?;
    if addr.ip().is_unspecified() {
        addr.set_ip(match addr {
            SocketAddr::V4(_) => std::net::Ipv4Addr::LOCALHOST.into(),
            SocketAddr::V6(_) => std::net::Ipv6Addr::LOCALHOST.into(),
        });
    }
    Ok(addr)
}

/// Ok when `GET /healthz` at `addr` answers 200 within `timeout`; the reason otherwise.
pub fn check(addr: SocketAddr, timeout: Duration) -> anyhow::Result<()> {
    let mut stream = TcpStream::connect_timeout(&addr, timeout)
        .map_err(|e| anyhow::anyhow!("cannot connect to {addr}: {e}"))?;
    stream.set_read_timeout(Some(timeout))?;
    stream.set_write_timeout(Some(timeout))?;
    // One write: `write!` on the stream sends each piece of the format as it comes.
    let request = format!(
        "GET /healthz HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nUser-Agent: trestle-healthcheck\r\n\r\n"
    );
    stream.write_all(request.as_bytes())?;
    let mut head = Vec::new();
    let mut buf = [0u8; 512];
    while !head.contains(&b'\n') && head.len() < 4096 {
        let n = stream
            .read(&mut buf)
            .map_err(|e| anyhow::anyhow!("no answer from {addr}: {e}"))?;
        if n == 0 {
            break;
        }
        head.extend_from_slice(&buf[..n]);
    }
    let line = String::from_utf8_lossy(&head);
    let line = line.lines().next().unwrap_or_default();
    match line.split_whitespace().nth(1) {
        Some("200") => Ok(()),
        Some(status) => anyhow::bail!("{addr} answered {status}: {line}"),
        None => anyhow::bail!("{addr} did not answer HTTP: {line:?}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::net::TcpListener;

    /// A server that answers one request with `answer`.
    fn answering(answer: &'static str) -> SocketAddr {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = listener.local_addr().unwrap();
        std::thread::spawn(move || {
            let (mut s, _) = listener.accept().unwrap();
            // The whole request, as a server reads it: closing with some of it unread resets
            // the connection under the client before it reads the answer.
            let mut request = Vec::new();
            let mut buf = [0u8; 1024];
            while !request.ends_with(b"\r\n\r\n") {
                let n = s.read(&mut buf).unwrap();
                assert!(n > 0, "the request ended early: {request:?}");
                request.extend_from_slice(&buf[..n]);
            }
            assert!(String::from_utf8_lossy(&request).starts_with("GET /healthz HTTP/1.1\r\n"));
            s.write_all(answer.as_bytes()).unwrap();
        });
        addr
    }

    #[test]
    fn healthy_only_on_a_200() {
        let t = Duration::from_secs(5);
        assert!(check(
            answering("HTTP/1.1 200 OK\r\ncontent-length: 2\r\n\r\nok"),
            t
        )
        .is_ok());
        let down = check(answering("HTTP/1.1 503 Service Unavailable\r\n\r\n"), t).unwrap_err();
        assert!(down.to_string().contains("503"), "{down}");
        assert!(check(answering("SSH-2.0-OpenSSH\r\n"), t).is_err());
        // Nobody listening.
        let free = TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap();
        assert!(check(free, t).is_err());
    }

    #[test]
    fn an_unspecified_listen_address_is_asked_on_loopback() {
        assert_eq!(
            target("0.0.0.0:8080").unwrap(),
            "127.0.0.1:8080".parse().unwrap()
        );
        assert_eq!(target("[::]:9").unwrap(), "[::1]:9".parse().unwrap());
        assert_eq!(
            target("127.0.0.1:7").unwrap(),
            "127.0.0.1:7".parse().unwrap()
        );
    }
}
