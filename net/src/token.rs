//! Bearer tokens. A token file holds one token per line (blank lines and
//! `#` comments skipped). A server accepts every token in its file; a
//! client sends the first one, or `PRECO_TOKEN`. Tokens are [`Secret`]s:
//! their `Debug` and `Display` print `***`, so no log line can carry one.

use crate::NetError;
use std::path::Path;

/// A token that never prints.
#[derive(Clone, PartialEq, Eq)]
pub struct Secret(String);

impl Secret {
    /// Wraps `value`; an empty or non-ASCII-printable token is refused (it
    /// must travel in an HTTP header).
    pub fn new(value: &str, source: &str) -> Result<Secret, NetError> {
        let v = value.trim();
        if v.is_empty() {
            return Err(NetError::Setting(format!("{source}: empty token")));
        }
        if !v.bytes().all(|b| (0x21..0x7f).contains(&b)) {
            return Err(NetError::Setting(format!(
                "{source}: a token must be printable ASCII without spaces"
            )));
        }
        Ok(Secret(v.to_string()))
    }

    /// The token itself, for the `authorization` header only.
    pub fn expose(&self) -> &str {
        &self.0
    }
}

impl std::fmt::Debug for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("***")
    }
}

impl std::fmt::Display for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("***")
    }
}

/// The tokens a server accepts; empty means no token is asked for.
#[derive(Clone, Debug, Default)]
pub struct TokenSet {
    tokens: Vec<Secret>,
}

impl TokenSet {
    /// Reads a token file (`--token-file`).
    pub fn read(path: &Path) -> Result<TokenSet, NetError> {
        let text = std::fs::read_to_string(path).map_err(|e| NetError::File {
            flag: "--token-file",
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        let mut tokens = Vec::new();
        for (i, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            tokens.push(Secret::new(
                line,
                &format!("--token-file {} line {}", path.display(), i + 1),
            )?);
        }
        if tokens.is_empty() {
            return Err(NetError::File {
                flag: "--token-file",
                path: path.to_path_buf(),
                message: "holds no token".into(),
            });
        }
        Ok(TokenSet { tokens })
    }

    /// A set of the given tokens.
    pub fn of(tokens: Vec<Secret>) -> TokenSet {
        TokenSet { tokens }
    }

    /// Whether tokens are asked for.
    pub fn is_empty(&self) -> bool {
        self.tokens.is_empty()
    }

    /// The first token (what a client in the same process sends).
    pub fn first(&self) -> Option<&Secret> {
        self.tokens.first()
    }

    /// The caller name of `presented` (`token-N`, N from 1), if accepted.
    /// Every token is compared in full, so the time taken says nothing about
    /// which bytes matched.
    pub fn check(&self, presented: &str) -> Option<String> {
        let mut found = None;
        for (i, t) in self.tokens.iter().enumerate() {
            if constant_time_eq(t.expose().as_bytes(), presented.as_bytes()) && found.is_none() {
                found = Some(format!("token-{}", i + 1));
            }
        }
        found
    }
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    let mut diff = (a.len() ^ b.len()) as u64;
    for i in 0..a.len().max(b.len()) {
        let x = a.get(i).copied().unwrap_or(0);
        let y = b.get(i).copied().unwrap_or(0);
        diff |= u64::from(x ^ y);
    }
    diff == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_token_never_prints() {
        let s = Secret::new("hunter2", "test").unwrap();
        assert_eq!(format!("{s} {s:?}"), "*** ***");
        let set = TokenSet::of(vec![s]);
        assert!(!format!("{set:?}").contains("hunter2"));
    }

    #[test]
    fn a_token_file_names_callers_by_line_order_and_skips_comments() {
        let dir = std::env::temp_dir().join(format!("preco-net-token-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("tokens");
        std::fs::write(&path, "# cluster\nalpha\n\n beta \n").unwrap();
        let set = TokenSet::read(&path).unwrap();
        assert_eq!(set.check("alpha").as_deref(), Some("token-1"));
        assert_eq!(set.check("beta").as_deref(), Some("token-2"));
        assert_eq!(set.check("alph"), None);
        assert_eq!(set.check("alphaa"), None);
        assert_eq!(set.check(""), None);
        std::fs::write(&path, "# nothing\n").unwrap();
        let e = TokenSet::read(&path).unwrap_err().to_string();
        assert!(
            e.contains("--token-file") && e.contains("holds no token"),
            "{e}"
        );
        std::fs::write(&path, "two words\n").unwrap();
        let e = TokenSet::read(&path).unwrap_err().to_string();
        assert!(e.contains("line 1"), "{e}");
        let e = TokenSet::read(&dir.join("missing"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
