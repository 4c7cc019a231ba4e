//! The layer around every call, for two statuses tonic gets wrong from the caller's side.
//!
//! **Deadlines.** tonic enforces the client's `grpc-timeout` itself, but answers CANCELLED
//! "Timeout expired" (its timeout error maps to CANCELLED), which reads as if the client had
//! given up. This layer sits just inside tonic's own timeout and arms a timer for the same
//! deadline first: tonic calls the inner service (this layer, which starts its timer) before it
//! starts its own, and polls the inner service before its timer. So whenever tonic's timer has
//! fired, ours has too, and the answer is DEADLINE_EXCEEDED. As with tonic's, expiry drops the
//! handler: a step in flight puts its episode's state back.
//!
//! **Requests that do not decode** (invalid UTF-8 in a string field, a truncated or garbage
//! message): tonic's prost codec answers INTERNAL, as if the server were broken. It is the
//! caller's fault: INVALID_ARGUMENT, with the decoder's message (which names the message and
//! field). A unary call's failure is a trailers-only response, rewritten here; a stream's
//! arrives in its handler, which maps it with [`request_status`]. (A codec of our own would not
//! need to recognise prost's message, but would change the generated code in `build.rs`;
//! tests/serve_hostile.rs holds the recognition to every kind of bad message.)

use prometheus::IntCounterVec;
use std::future::Future;
use std::pin::Pin;
use std::task::{Context, Poll};
use std::time::Duration;
use tonic::Status;
use tonic::codegen::{Service, http};

/// Wraps every service of the server in [`Call`].
#[derive(Clone)]
pub struct CallLayer {
    /// Failed requests by status code: the layer counts the ones it answers.
    pub errors: IntCounterVec,
}

impl<S> tower_layer::Layer<S> for CallLayer {
    type Service = Call<S>;

    fn layer(&self, inner: S) -> Call<S> {
        Call {
            inner,
            errors: self.errors.clone(),
        }
    }
}

/// A service whose calls end with DEADLINE_EXCEEDED at their `grpc-timeout`, and whose requests
/// that do not decode get INVALID_ARGUMENT.
#[derive(Clone)]
pub struct Call<S> {
    inner: S,
    errors: IntCounterVec,
}

impl<S, B, R> Service<http::Request<B>> for Call<S>
where
    S: Service<http::Request<B>, Response = http::Response<R>>,
    S::Future: Send + 'static,
    R: Default,
{
    type Response = http::Response<R>;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, S::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        let timeout = grpc_timeout(req.headers());
        let call = self.inner.call(req);
        // Armed here, in `call`, not in the future: before tonic arms its own timer.
        let expiry = timeout.map(|t| (t, tokio::time::sleep(t)));
        let errors = self.errors.clone();
        Box::pin(async move {
            let Some((timeout, expiry)) = expiry else {
                return call.await.map(|r| undecodable_request(r, &errors));
            };
            tokio::select! {
                biased;
                r = call => r.map(|r| undecodable_request(r, &errors)),
                () = expiry => {
                    errors.with_label_values(&["DeadlineExceeded"]).inc();
                    let msg = format!("the call's deadline ({timeout:?}) passed before its reply");
                    Ok(Status::deadline_exceeded(msg).into_http())
                }
            }
        })
    }
}

/// A status from reading a request: a message that does not decode is the caller's fault
/// (INVALID_ARGUMENT); any other status is passed on as it is.
pub fn request_status(s: Status) -> Status {
    // tonic's prost codec: `Status::internal(prost::DecodeError::to_string())`.
    if s.code() == tonic::Code::Internal
        && s.message().starts_with("failed to decode Protobuf message")
    {
        Status::invalid_argument(format!("the request does not decode: {}", s.message()))
    } else {
        s
    }
}

/// Rewrites a trailers-only response for a request that did not decode (see
/// [`request_status`]); other responses pass untouched.
fn undecodable_request<R>(mut r: http::Response<R>, errors: &IntCounterVec) -> http::Response<R> {
    let Some(status) = Status::from_header_map(r.headers()) else {
        return r;
    };
    if status.code() != tonic::Code::Internal {
        return r;
    }
    let fixed = request_status(status);
    if fixed.code() == tonic::Code::InvalidArgument && fixed.add_header(r.headers_mut()).is_ok() {
        errors.with_label_values(&["InvalidArgument"]).inc();
    }
    r
}

/// The `grpc-timeout` header (1-8 digits and a unit, H M S m u n), if present and valid; an
/// invalid one is ignored, as tonic ignores it.
fn grpc_timeout(headers: &http::HeaderMap) -> Option<Duration> {
    let v = headers.get("grpc-timeout")?.to_str().ok()?;
    let (digits, unit) = v.split_at(v.len().checked_sub(1)?);
    if digits.is_empty() || digits.len() > 8 {
        return None;
    }
    let n: u64 = digits.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n * 3600),
        "M" => Duration::from_secs(n * 60),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_grpc_timeout_header() {
        let parse = |v: &str| {
            let mut h = http::HeaderMap::new();
            h.insert("grpc-timeout", v.parse().unwrap());
            grpc_timeout(&h)
        };
        assert_eq!(parse("1m"), Some(Duration::from_millis(1)));
        assert_eq!(parse("30000000u"), Some(Duration::from_secs(30)));
        assert_eq!(parse("2H"), Some(Duration::from_secs(7200)));
        for bad in ["m", "1", "123456789S", "1x", "-1m"] {
            assert_eq!(parse(bad), None, "{bad}");
        }
        assert_eq!(grpc_timeout(&http::HeaderMap::new()), None);
    }
}
