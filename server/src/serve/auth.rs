//! API keys, checked in one layer around every service, which also names each call's episode
//! owner ([`Owner`]) for the handlers.
//!
//! A call presents `authorization: Bearer <key>`. The key is hashed (SHA-256) and the digest
//! compared in constant time with every configured key's digest, so neither the time a check takes
//! nor its answer says how much of a key was right, how long a key is, or which key came close;
//! a missing and a wrong key get the same UNAUTHENTICATED with the same fixed message. Keys are
//! never logged, and an episode's owner is the key's digest, not the key.
//!
//! Health stays open unless `--auth-health`: Kubernetes' gRPC probes cannot send metadata.
//! Reflection, which lists the API, is closed with the rest unless `--open-reflection`.

use super::owner::{EpisodeOwner, Owner};
use prometheus::IntCounterVec;
use sha2::{Digest, Sha256};
use std::future::Future;
use std::path::PathBuf;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use subtle::ConstantTimeEq;
use tonic::Status;
use tonic::codegen::{Service, http};
use tonic::transport::server::{TcpConnectInfo, TlsConnectInfo};

/// The one answer to a call without a valid key: the same for a missing and a wrong one.
pub const UNAUTHENTICATED: &str = "this call needs a valid API key: authorization: Bearer <key>";

/// Who may call, and who owns an episode: `skilldiffuser serve`'s access flags.
#[derive(Debug, Clone, clap::Args)]
pub struct AuthConfig {
    /// An API key clients must send as `authorization: Bearer KEY` (repeat for several; in the
    /// environment, comma-separated). A command line is visible to every user of the machine:
    /// prefer --api-keys-file or the environment.
    #[arg(
        long = "api-key",
        env = "SKILLDIFFUSER_API_KEY",
        value_delimiter = ',',
        value_name = "KEY",
        hide_env_values = true
    )]
    pub api_keys: Vec<ApiKey>,
    /// A file of API keys, one a line (blank lines and lines starting with `#` are skipped).
    #[arg(long, env = "SKILLDIFFUSER_API_KEYS_FILE", value_name = "FILE")]
    pub api_keys_file: Option<PathBuf>,
    /// With keys: health checks need one too (Kubernetes' gRPC probes cannot send it).
    #[arg(long, env = "SKILLDIFFUSER_AUTH_HEALTH",
          value_parser = clap::builder::BoolishValueParser::new())]
    pub auth_health: bool,
    /// With keys: reflection needs none.
    #[arg(long, env = "SKILLDIFFUSER_OPEN_REFLECTION",
          value_parser = clap::builder::BoolishValueParser::new())]
    pub open_reflection: bool,
    /// Who owns an episode without keys (with keys, the key that started it): `connection`, the
    /// connection that started it (other connections get NOT_FOUND), or `none`, anyone who names
    /// its id (behind a proxy that spreads a client's calls over connections of its own).
    #[arg(long, env = "SKILLDIFFUSER_EPISODE_OWNER", value_enum,
          default_value_t = EpisodeOwner::Connection)]
    pub episode_owner: EpisodeOwner,
}

/// An API key; `Debug` never shows it.
#[derive(Clone)]
pub struct ApiKey(String);

impl std::fmt::Debug for ApiKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("ApiKey(..)")
    }
}

impl std::str::FromStr for ApiKey {
    type Err = String;

    /// Printable ASCII without spaces: what an HTTP/2 header carries unchanged.
    fn from_str(s: &str) -> Result<Self, String> {
        if s.is_empty() || !s.bytes().all(|b| b.is_ascii_graphic()) {
            return Err("an API key is 1 or more printable ASCII characters, no spaces".into());
        }
        Ok(Self(s.to_owned()))
    }
}

fn digest(key: &str) -> [u8; 32] {
    Sha256::digest(key.as_bytes()).into()
}

/// The configured keys, by digest.
pub struct ApiKeys {
    digests: Vec<[u8; 32]>,
}

impl ApiKeys {
    /// The keys of `cfg` (flags, environment and file); `None` if there are none (auth off).
    pub fn load(cfg: &AuthConfig) -> anyhow::Result<Option<Self>> {
        let mut keys = cfg.api_keys.clone();
        if let Some(path) = &cfg.api_keys_file {
            let text = std::fs::read_to_string(path)
                .map_err(|e| anyhow::anyhow!("reading --api-keys-file {}: {e}", path.display()))?;
            for (n, line) in text.lines().enumerate() {
                let line = line.trim();
                if line.is_empty() || line.starts_with('#') {
                    continue;
                }
                // The line itself is not quoted: it may be a key with a typo in it.
                let key = line
                    .parse()
                    .map_err(|e| anyhow::anyhow!("{} line {}: {e}", path.display(), n + 1))?;
                keys.push(key);
            }
            anyhow::ensure!(!keys.is_empty(), "{} holds no API key", path.display());
        }
        if keys.is_empty() {
            anyhow::ensure!(
                !cfg.auth_health,
                "--auth-health needs API keys (--api-key or --api-keys-file)"
            );
            return Ok(None);
        }
        let digests = keys.iter().map(|k| digest(&k.0)).collect();
        Ok(Some(Self { digests }))
    }

    /// The digest of `presented` if it is one of the keys. Every key is compared, in constant
    /// time, whatever the answer.
    pub fn check(&self, presented: &str) -> Option<[u8; 32]> {
        let d = digest(presented);
        let found = self
            .digests
            .iter()
            .fold(subtle::Choice::from(0), |found, k| found | k.ct_eq(&d));
        bool::from(found).then_some(d)
    }
}

/// The key of an `authorization: Bearer <key>` header (the scheme in any case).
fn bearer(headers: &http::HeaderMap) -> Option<&str> {
    let v = headers.get(http::header::AUTHORIZATION)?.to_str().ok()?;
    let (scheme, key) = v.split_once(' ')?;
    scheme.eq_ignore_ascii_case("bearer").then(|| key.trim())
}

/// The TCP peer of a call, over TLS or not.
fn peer(ext: &http::Extensions) -> Option<std::net::SocketAddr> {
    ext.get::<TcpConnectInfo>()
        .and_then(TcpConnectInfo::remote_addr)
        .or_else(|| {
            ext.get::<TlsConnectInfo<TcpConnectInfo>>()
                .and_then(|i| i.get_ref().remote_addr())
        })
}

/// Wraps every service of the server in [`Auth`].
#[derive(Clone)]
pub struct AuthLayer {
    keys: Option<Arc<ApiKeys>>,
    auth_health: bool,
    open_reflection: bool,
    owner: EpisodeOwner,
    errors: IntCounterVec,
}

impl AuthLayer {
    /// The layer for `cfg` (fails on an unreadable or bad keys file); rejected calls are
    /// counted in `errors`.
    pub fn new(cfg: &AuthConfig, errors: IntCounterVec) -> anyhow::Result<Self> {
        Ok(Self {
            keys: ApiKeys::load(cfg)?.map(Arc::new),
            auth_health: cfg.auth_health,
            open_reflection: cfg.open_reflection,
            owner: cfg.episode_owner,
            errors,
        })
    }

    /// Whether calls need a key.
    pub fn enabled(&self) -> bool {
        self.keys.is_some()
    }

    /// Who owns an episode when no key is presented.
    pub fn episode_owner(&self) -> EpisodeOwner {
        self.owner
    }

    /// Whether a call to `path` (`/package.Service/Method`) needs no key.
    fn open(&self, path: &str) -> bool {
        let service = path.trim_start_matches('/').split('/').next().unwrap_or("");
        match service {
            "grpc.health.v1.Health" => !self.auth_health,
            "grpc.reflection.v1.ServerReflection" | "grpc.reflection.v1alpha.ServerReflection" => {
                self.open_reflection
            }
            _ => false,
        }
    }
}

impl<S> tower_layer::Layer<S> for AuthLayer {
    type Service = Auth<S>;

    fn layer(&self, inner: S) -> Auth<S> {
        Auth {
            inner,
            layer: self.clone(),
        }
    }
}

/// A service whose calls need a valid API key (when keys are configured), and carry their
/// episode [`Owner`] in their extensions.
#[derive(Clone)]
pub struct Auth<S> {
    inner: S,
    layer: AuthLayer,
}

impl<S, B, R> Service<http::Request<B>> for Auth<S>
where
    S: Service<http::Request<B>, Response = http::Response<R>>,
    S::Future: Send + 'static,
    S::Error: Send + 'static,
    R: Default + Send + 'static,
{
    type Response = http::Response<R>;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, S::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut req: http::Request<B>) -> Self::Future {
        let l = &self.layer;
        let key = match &l.keys {
            None => None,
            Some(keys) => match bearer(req.headers()).and_then(|k| keys.check(k)) {
                Some(digest) => Some(digest),
                None if l.open(req.uri().path()) => None,
                None => {
                    l.errors.with_label_values(&["Unauthenticated"]).inc();
                    let reply = Status::unauthenticated(UNAUTHENTICATED).into_http();
                    return Box::pin(std::future::ready(Ok(reply)));
                }
            },
        };
        let owner = Owner::of(key, peer(req.extensions()), l.owner);
        req.extensions_mut().insert(owner);
        Box::pin(self.inner.call(req))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn keys(list: &[&str]) -> ApiKeys {
        let cfg = AuthConfig {
            api_keys: list.iter().map(|k| k.parse().unwrap()).collect(),
            api_keys_file: None,
            auth_health: false,
            open_reflection: false,
            episode_owner: EpisodeOwner::Connection,
        };
        ApiKeys::load(&cfg).unwrap().unwrap()
    }

    #[test]
    fn only_a_configured_key_passes_and_is_known_by_its_digest() {
        let k = keys(&["alpha", "beta"]);
        assert_eq!(k.check("beta"), Some(digest("beta")));
        for bad in ["", "alph", "alphaa", "ALPHA", "gamma"] {
            assert_eq!(k.check(bad), None, "{bad}");
        }
    }

    #[test]
    fn the_bearer_scheme_is_read_in_any_case_and_nothing_else_is() {
        let h = |v: &str| {
            let mut h = http::HeaderMap::new();
            h.insert(http::header::AUTHORIZATION, v.parse().unwrap());
            bearer(&h).map(str::to_owned)
        };
        assert_eq!(h("Bearer k1").as_deref(), Some("k1"));
        assert_eq!(h("bearer k1").as_deref(), Some("k1"));
        assert_eq!(h("Basic k1"), None);
        assert_eq!(h("k1"), None);
        assert_eq!(bearer(&http::HeaderMap::new()), None);
    }

    #[test]
    fn a_keys_file_skips_comments_and_blank_lines_and_names_a_bad_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("keys");
        std::fs::write(&path, "# ops\n\n  k-one  \nk-two\n").unwrap();
        let mut cfg = AuthConfig {
            api_keys: vec![],
            api_keys_file: Some(path.clone()),
            auth_health: true,
            open_reflection: false,
            episode_owner: EpisodeOwner::Connection,
        };
        let k = ApiKeys::load(&cfg).unwrap().unwrap();
        assert!(k.check("k-one").is_some() && k.check("k-two").is_some());
        assert!(k.check("# ops").is_none());
        std::fs::write(&path, "ok\nnot ok\n").unwrap();
        let err = ApiKeys::load(&cfg).err().unwrap().to_string();
        assert!(err.contains("line 2") && !err.contains("not ok"), "{err}");
        cfg.api_keys_file = None;
        let err = ApiKeys::load(&cfg).err().unwrap().to_string();
        assert!(err.contains("--auth-health needs"), "{err}");
    }
}
