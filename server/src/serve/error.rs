//! Every way a request can fail, and the one table that maps it to a gRPC status.

use std::time::Duration;
use tonic::{Code, Status};

/// A request's failure.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// A field of the request is invalid; the message names it.
    #[error("{field}: {reason}")]
    InvalidArgument {
        /// The field, e.g. `observation.state`.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// No episode has this id.
    #[error("episode {0:?} not found (start it with StartEpisode)")]
    UnknownEpisode(String),
    /// The episode existed but was evicted for being idle.
    #[error("episode {0:?} was evicted after {1:?} idle; start it again")]
    EvictedEpisode(String, Duration),
    /// Another step of the same episode is being computed.
    #[error("episode {0:?} already has a step in flight; wait for its reply")]
    EpisodeBusy(String),
    /// The episode was ended or restarted (`.1`) while this step was being computed; the
    /// step's result belonged to the old episode and was discarded.
    #[error("episode {0:?} was {1} while this step was in flight; its result was discarded")]
    EpisodeSuperseded(String, &'static str),
    /// A stream asked to start an episode whose id is live (streams start only their own).
    #[error(
        "episode {0:?} is already live; a PlanStream starts an episode of its own: use another id, or none for a server-generated one"
    )]
    EpisodeExists(String),
    /// The episode store is full.
    #[error(
        "the server already holds its maximum of {0} episodes; end some, or wait for idle ones to expire"
    )]
    TooManyEpisodes(usize),
    /// Too many requests in flight.
    #[error("the server is at its limit of {0} requests in flight; retry with backoff")]
    Overloaded(usize),
    /// The model is still loading, or failed to.
    #[error("the model is not ready yet")]
    NotReady,
    /// A bug or a model failure.
    #[error("internal error: {0}")]
    Internal(String),
    /// A message of the request could not be read (it does not decode, or is over the
    /// transport's size limit): the status the transport gave it, passed on as it is.
    #[error("{}", .0.message())]
    Request(Status),
}

impl ServeError {
    /// Shorthand for [`ServeError::InvalidArgument`].
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::InvalidArgument {
            field: field.into(),
            reason: reason.into(),
        }
    }

    /// The status code of this error.
    pub fn code(&self) -> Code {
        match self {
            Self::InvalidArgument { .. } => Code::InvalidArgument,
            Self::UnknownEpisode(_) | Self::EvictedEpisode(..) => Code::NotFound,
            Self::EpisodeBusy(_) | Self::EpisodeSuperseded(..) => Code::Aborted,
            Self::EpisodeExists(_) => Code::AlreadyExists,
            Self::TooManyEpisodes(_) | Self::Overloaded(_) => Code::ResourceExhausted,
            Self::NotReady => Code::Unavailable,
            Self::Internal(_) => Code::Internal,
            Self::Request(s) => s.code(),
        }
    }
}

impl From<ServeError> for Status {
    fn from(e: ServeError) -> Self {
        match e {
            ServeError::Request(s) => s,
            e => Status::new(e.code(), e.to_string()),
        }
    }
}

impl From<anyhow::Error> for ServeError {
    fn from(e: anyhow::Error) -> Self {
        Self::Internal(format!("{e:#}"))
    }
}
