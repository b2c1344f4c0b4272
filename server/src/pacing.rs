//! How fast a REST request body must arrive (docs/serving.md, "Connections"): whole within a
//! total deadline, and after a grace period at no less than a minimum rate on average, so that
//! a body trickled a byte at a time cannot hold a request open (the pause between two pieces
//! is bounded separately, by tower-http's body timeout). A body that falls behind ends with
//! [`BodyTooSlow`], which the JSON extractor answers with 408.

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
pub struct BodyPace {
    /// The whole body within this long of the request's arrival.
    pub deadline: Duration,
    /// Bytes per second on average, once [`GRACE`] is over.
    pub min_rate: u64,
}

impl BodyPace {
    /// When a body that has delivered `received` bytes falls behind: at the total deadline, or
    /// once `GRACE + received / min_rate` has passed without more, whichever comes first.
    pub fn due(&self, received: u64) -> Duration {
        let earned = Duration::from_secs_f64(received as f64 / self.min_rate.max(1) as f64);
        self.deadline.min(GRACE + earned)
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
pub struct PacedBody {
    inner: Body,
    pace: BodyPace,
    started: Instant,
    received: u64,
    alarm: Pin<Box<Sleep>>,
}

impl PacedBody {
    pub fn new(inner: Body, pace: BodyPace) -> PacedBody {
        let started = Instant::now();
        PacedBody {
            inner,
            pace,
            started,
            received: 0,
            alarm: Box::pin(tokio::time::sleep_until(started + pace.due(0))),
        }
    }

    fn too_slow(&self) -> BodyTooSlow {
        let elapsed = self.started.elapsed().as_millis();
        BodyTooSlow(if self.started.elapsed() >= self.pace.deadline {
            format!("the body was not complete within {elapsed} ms (--body-deadline-ms)")
        } else {
            format!(
                "the body arrived at {} bytes in {elapsed} ms, below {} bytes/s after the first {} s (--min-body-rate)",
                self.received,
                self.pace.min_rate,
                GRACE.as_secs()
            )
        })
    }
}

impl http_body::Body for PacedBody {
    type Data = Bytes;
    type Error = axum::BoxError;

    fn poll_frame(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<Frame<Bytes>, Self::Error>>> {
        let this = &mut *self;
        match Pin::new(&mut this.inner).poll_frame(cx) {
            Poll::Ready(Some(Ok(frame))) => {
                if let Some(data) = frame.data_ref() {
                    this.received += data.len() as u64;
                    let due = this.started + this.pace.due(this.received);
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
        let pace = BodyPace { deadline: Duration::from_secs(60), min_rate: 1000 };
        assert_eq!(pace.due(0), GRACE);
        assert_eq!(pace.due(2_000), GRACE + Duration::from_secs(2));
        assert_eq!(pace.due(1_000_000), Duration::from_secs(60), "the total deadline caps it");
        // A byte every 1.5 s earns 1.5 ms a byte: it falls behind at about 5 s.
        let trickled = (1..100u64).find(|&n| Duration::from_millis(1500 * n) > pace.due(n)).unwrap();
        assert_eq!(trickled, 4);
    }
}
