//! The token rule of the servers this binary starts (a learner, `hexgait serve`, `hexgait up`).

use anyhow::{bail, Result};

/// Refuses a token too weak to guard a server (`hexgait_learner::server::weak_token`: shorter
/// than 16 characters, or a template's placeholder) before anything starts or is written.
pub fn strong_token(token: Option<&str>) -> Result<()> {
    if let Some(why) = token.and_then(hexgait_learner::server::weak_token) {
        bail!("the token is refused: {why}; make one with `openssl rand -hex 32`");
    }
    Ok(())
}
