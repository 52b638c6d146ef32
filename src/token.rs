//! The token rule of the servers this binary starts (a learner, `hexgait serve`, `hexgait up`),
//! and the fresh tokens `hexgait up` (and `hexgait run`) draw when none is given.

use anyhow::{Context, Result};

/// Refuses a pair of tokens a server would refuse (`hexgait_learner::server::TokenCheck::new`:
/// one too weak to guard a server, `hexgait_learner::server::weak_token`: shorter than 16
/// characters, or a template's placeholder; a read token without the write token or equal to
/// it), before anything starts or is written.
pub fn usable_tokens(token: Option<&str>, read_token: Option<&str>) -> Result<()> {
    hexgait_learner::server::TokenCheck::new(token, read_token)?;
    Ok(())
}

/// The warning a server gives when it listens where other machines can reach it with no token:
/// anyone who reaches the port may then push transitions, take the weights and plan.
pub fn open_to_network_warning(addr: std::net::SocketAddr, token: Option<&str>) -> Option<String> {
    (!addr.ip().is_loopback() && token.is_none()).then(|| {
        format!(
            "warning: listening on {addr}, reachable from other machines, with no token: anyone \
             who reaches it can call every method; set HEXGAIT_TOKEN (openssl rand -hex 32), or \
             listen on 127.0.0.1"
        )
    })
}

/// Bytes of a token [`fresh_token`] draws.
pub const FRESH_TOKEN_BYTES: usize = 32;

/// A new token: [`FRESH_TOKEN_BYTES`] bytes from the operating system's random source
/// (`getrandom` through `rand`'s `OsRng`), as 64 lower-case hex digits.
pub fn fresh_token() -> Result<String> {
    use rand::TryRngCore;
    let mut bytes = [0u8; FRESH_TOKEN_BYTES];
    rand::rngs::OsRng
        .try_fill_bytes(&mut bytes)
        .context("drawing a token from the operating system's random source")?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

/// Writes `token` to `path` readable by its owner only (mode 0600, set when the file is made,
/// so it is never readable by others, not even for a moment), replacing what was there.
pub fn write_private(path: &std::path::Path, token: &str) -> Result<()> {
    hexgait_agents::durable::write_private(path, format!("{token}\n").as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_server_open_to_the_network_without_a_token_is_warned_about() {
        let any: std::net::SocketAddr = "0.0.0.0:50051".parse().unwrap();
        let lo: std::net::SocketAddr = "127.0.0.1:50051".parse().unwrap();
        let w = open_to_network_warning(any, None).expect("warned");
        assert!(w.contains("0.0.0.0:50051") && w.contains("no token"), "{w}");
        assert_eq!(
            open_to_network_warning(any, Some("t0ken-t0ken-t0ken")),
            None
        );
        assert_eq!(open_to_network_warning(lo, None), None);
    }

    #[test]
    fn a_fresh_token_is_64_hex_digits_strong_and_new_each_time() {
        let a = fresh_token().unwrap();
        let b = fresh_token().unwrap();
        assert_eq!(a.len(), 2 * FRESH_TOKEN_BYTES);
        assert!(a
            .bytes()
            .all(|c| c.is_ascii_hexdigit() && !c.is_ascii_uppercase()));
        assert_ne!(a, b);
        assert!(usable_tokens(Some(&a), Some(&b)).is_ok());
        assert!(usable_tokens(Some(&a), Some(&a)).is_err());
    }

    #[test]
    fn a_private_token_file_has_mode_0600_and_holds_the_token() {
        use std::os::unix::fs::PermissionsExt;
        let dir = std::env::temp_dir().join(format!("hexgait-token-file-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("token");
        std::fs::write(&p, "old").unwrap();
        write_private(&p, "0123456789abcdef0123").unwrap();
        let mode = std::fs::metadata(&p).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600);
        assert_eq!(
            std::fs::read_to_string(&p).unwrap(),
            "0123456789abcdef0123\n"
        );
        std::fs::remove_dir_all(&dir).ok();
    }
}
