//! How fast a request body must arrive (docs/serving.md, "Connections"). A REST body, and a
//! unary gRPC request, must be whole within a total deadline and, after a grace period, arrive
//! at no less than a minimum rate on average, so that a body trickled a byte at a time cannot
//! hold a request open (the pause between two pieces of a REST body is bounded separately, by
//! tower-http's body timeout). A streaming gRPC request may stay open as long as it likes but
//! not fall silent for longer than an idle limit. A body that falls behind ends with
//! [`BodyTooSlow`], which REST answers with 408 and gRPC with DEADLINE_EXCEEDED.

use axum::body::{Body, Bytes};
use http_body::{Frame, SizeHint};
use std::future::Future;
use std::pin::Pin;
use std::task::{Context, Poll};
use std::time::Duration;
use tokio::time::{Instant, Sleep};

/// Time every body has before the minimum rate applies: small bodies on slow links finish
/// within it, whatever the rate.
pub const GRACE: Duration = Duration::from_secs(5);

/// The pace a body must keep.
#[derive(Debug, Clone, Copy)]
pub enum BodyPace {
    /// Whole within `deadline` of the request's arrival, and `min_rate` bytes per second on
    /// average once [`GRACE`] is over.
    Whole { deadline: Duration, min_rate: u64 },
    /// Never silent for longer than this (a stream of messages).
    Idle(Duration),
}

impl BodyPace {
    /// When a body that has delivered `received` bytes, the last of them at `last`, falls
    /// behind (both times since the request's arrival): a whole body at its deadline or once
    /// `GRACE + received / min_rate` has passed, whichever comes first; a stream once it has
    /// been silent for its limit.
    pub fn due(&self, received: u64, last: Duration) -> Duration {
        match *self {
            BodyPace::Whole { deadline, min_rate } => {
                deadline.min(GRACE + Duration::from_secs_f64(received as f64 / min_rate.max(1) as f64))
            }
            BodyPace::Idle(limit) => last + limit,
        }
    }
}

/// Why a body was cut off; its message names the flag.
#[derive(Debug)]
pub struct BodyTooSlow(pub String);

impl std::fmt::Display for BodyTooSlow {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for BodyTooSlow {}

/// A request body held to a [`BodyPace`].
pub struct PacedBody<B = Body> {
    inner: B,
    pace: BodyPace,
    started: Instant,
    received: u64,
    alarm: Pin<Box<Sleep>>,
}

impl<B> PacedBody<B> {
    pub fn new(inner: B, pace: BodyPace) -> PacedBody<B> {
        let started = Instant::now();
        let alarm = Box::pin(tokio::time::sleep_until(started + pace.due(0, Duration::ZERO)));
        PacedBody { inner, pace, started, received: 0, alarm }
    }

    fn too_slow(&self) -> BodyTooSlow {
        let elapsed = self.started.elapsed();
        let ms = elapsed.as_millis();
        BodyTooSlow(match self.pace {
            BodyPace::Whole { deadline, .. } if elapsed >= deadline => {
                format!("the body was not complete within {ms} ms (--body-deadline-ms)")
            }
            BodyPace::Whole { min_rate, .. } => format!(
                "the body arrived at {} bytes in {ms} ms, below {min_rate} bytes/s after the first {} s \
                 (--min-body-rate)",
                self.received,
                GRACE.as_secs()
            ),
            BodyPace::Idle(limit) => {
                format!("the stream sent nothing for {} ms (--session-ttl-ms)", limit.as_millis())
            }
        })
    }
}

impl<B> http_body::Body for PacedBody<B>
where
    B: http_body::Body<Data = Bytes> + Unpin,
    B::Error: Into<axum::BoxError>,
{
    type Data = Bytes;
    type Error = axum::BoxError;

    fn poll_frame(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<Frame<Bytes>, Self::Error>>> {
        let this = &mut *self;
        match Pin::new(&mut this.inner).poll_frame(cx) {
            Poll::Ready(Some(Ok(frame))) => {
                if let Some(data) = frame.data_ref() {
                    this.received += data.len() as u64;
                    let due = this.started + this.pace.due(this.received, this.started.elapsed());
                    this.alarm.as_mut().reset(due);
                }
                return Poll::Ready(Some(Ok(frame)));
            }
            Poll::Ready(other) => return Poll::Ready(other.map(|r| r.map_err(Into::into))),
            Poll::Pending => {}
        }
        match this.alarm.as_mut().poll(cx) {
            Poll::Ready(()) => Poll::Ready(Some(Err(this.too_slow().into()))),
            Poll::Pending => Poll::Pending,
        }
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_body_is_due_after_the_grace_and_its_bytes_at_the_minimum_rate_capped_by_the_deadline() {
        let pace = BodyPace::Whole { deadline: Duration::from_secs(60), min_rate: 1000 };
        let never = Duration::ZERO;
        assert_eq!(pace.due(0, never), GRACE);
        assert_eq!(pace.due(2_000, never), GRACE + Duration::from_secs(2));
        assert_eq!(pace.due(1_000_000, never), Duration::from_secs(60), "the total deadline caps it");
        // A byte every 1.5 s earns 1 ms a byte: it falls behind at about 5 s.
        let trickled = (1..100u64).find(|&n| Duration::from_millis(1500 * n) > pace.due(n, never)).unwrap();
        assert_eq!(trickled, 4);
    }

    #[test]
    fn a_stream_is_due_once_silent_for_its_limit_however_long_it_has_been_open() {
        let pace = BodyPace::Idle(Duration::from_secs(600));
        assert_eq!(pace.due(0, Duration::ZERO), Duration::from_secs(600));
        assert_eq!(pace.due(10, Duration::from_secs(3_000)), Duration::from_secs(3_600));
    }
}
