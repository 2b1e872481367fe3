//! Admission: the in-flight slot a request holds until it is answered, its deadline, and the count of
//! requests whose client went away.

use std::{
    sync::atomic::Ordering,
    time::{Duration, Instant},
};

use tokio::sync::OwnedSemaphorePermit;

use super::{CallContext, Service};
use crate::serve::{errors::ServiceError, metrics::Metrics};

/// Counts a request as cancelled when its future is dropped before it finished (the client went away): the
/// gRPC or HTTP connection dropped the handler, wherever it was waiting (features, queue, scoring).
struct CancelGuard {
    metrics: Metrics,
    done: bool,
}

impl Drop for CancelGuard {
    fn drop(&mut self) {
        if !self.done {
            self.metrics.reject("cancelled");
        }
    }
}

/// A request's hold on an in-flight slot; released when the answer is sent.
pub struct Admission {
    _permit: OwnedSemaphorePermit,
    metrics: Metrics,
}

impl Drop for Admission {
    fn drop(&mut self) {
        self.metrics.inflight.dec();
    }
}

impl Service {
    pub(super) fn admit(&self) -> Result<Admission, ServiceError> {
        if !self.inner.accepting.load(Ordering::SeqCst) {
            self.inner.metrics.reject("unavailable");
            let reason = if self.inner.draining.load(Ordering::SeqCst) { "shutting down" } else { "not ready" };
            return Err(ServiceError::Unavailable { reason: reason.into() });
        }
        match self.inner.inflight.clone().try_acquire_owned() {
            Ok(permit) => {
                self.inner.metrics.inflight.inc();
                Ok(Admission { _permit: permit, metrics: self.inner.metrics.clone() })
            }
            Err(_) => {
                self.inner.metrics.reject("inflight_limit");
                Err(ServiceError::Overloaded {
                    reason: "too many requests in flight",
                    retry_after: Duration::from_millis(100),
                })
            }
        }
    }

    /// Takes an in-flight slot for a request whose body is still to be read (REST admits before reading, so
    /// an overloaded server refuses a request before paying for its body); pass it to the `*_admitted` calls.
    pub fn admit_request(&self) -> Result<Admission, ServiceError> {
        self.admit()
    }

    pub(super) fn deadline(&self, ctx: &CallContext, own: Option<Duration>, start: Instant) -> Instant {
        let mut d = start + self.inner.cfg.default_timeout();
        if let Some(t) = own {
            d = d.min(start + t);
        }
        if let Some(t) = ctx.deadline {
            d = d.min(t);
        }
        d
    }

    pub(super) fn invalid(&self, v: Vec<crate::scene::FieldViolation>) -> ServiceError {
        self.inner.metrics.reject("invalid");
        ServiceError::InvalidArgument(v)
    }

    /// Runs a request's future, counting it as cancelled if it is dropped before it finishes.
    pub async fn counting_cancellation<T>(&self, fut: impl std::future::Future<Output = T>) -> T {
        let mut guard = CancelGuard { metrics: self.inner.metrics.clone(), done: false };
        let result = fut.await;
        guard.done = true;
        result
    }
}
