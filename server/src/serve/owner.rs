//! Whose an episode is. With API keys on, the key's (by its digest); without, the connection's,
//! or, with `--episode-owner none`, everyone's.
//!
//! Ownership exists because episode ids are names any caller can send: without it, whoever knows
//! or guesses an id can step, end or restart someone else's episode. The connection is the owner
//! a server without keys can tell apart for free, but it breaks behind a proxy that multiplexes
//! many clients over connections of its own and spreads one client's calls over several of them
//! (Envoy in deploy/k8s): there the proxy's routing must keep an episode together, and `none`
//! shares episodes between everyone who can reach the server.

use std::net::SocketAddr;

/// `--episode-owner`: who owns an episode when API keys are off (with keys, the key always does).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum EpisodeOwner {
    /// The connection that started it: other connections cannot see it.
    Connection,
    /// Nobody: any caller can name any episode (behind a multiplexing proxy).
    None,
}

/// The owner of an episode, as the store keys it ([`super::episodes::EpisodeKey`]).
#[derive(Clone, PartialEq, Eq, Hash)]
pub enum Owner {
    /// Everyone's (`--episode-owner none`, no API keys).
    Shared,
    /// One connection's: its peer address (the server only accepts TCP, so every call has one).
    Connection(SocketAddr),
    /// One API key's: the SHA-256 of the key, never the key itself.
    Key([u8; 32]),
}

/// Shows the kind of owner only: a key's digest would let weak keys be guessed offline, and an
/// address is the caller's, not the log reader's.
impl std::fmt::Debug for Owner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Shared => "Shared",
            Self::Connection(_) => "Connection(..)",
            Self::Key(_) => "Key(..)",
        })
    }
}

impl Owner {
    /// The owner of a call: the key it authenticated with (`key`, its digest), else by `mode`
    /// its connection (`peer`) or nobody.
    pub fn of(key: Option<[u8; 32]>, peer: Option<SocketAddr>, mode: EpisodeOwner) -> Self {
        match (key, mode, peer) {
            (Some(digest), _, _) => Self::Key(digest),
            (None, EpisodeOwner::Connection, Some(addr)) => Self::Connection(addr),
            // No peer address means a transport other than TCP, which `serve` never listens on.
            (None, EpisodeOwner::Connection, None) | (None, EpisodeOwner::None, _) => Self::Shared,
        }
    }

    /// The owner the auth layer put on `req` (`Shared` for a call that did not pass through it:
    /// the handlers' own unit tests).
    pub fn of_request<T>(req: &tonic::Request<T>) -> Self {
        req.extensions()
            .get::<Self>()
            .cloned()
            .unwrap_or(Self::Shared)
    }
}
