//! The time a caller gives PDM-Closed's map search: the route search (BFS over roadblocks, Dijkstra over
//! lanes) is quadratic in the lane graph, so a hostile graph within the size limits can still cost seconds. The
//! service runs the search under its request's deadline ([`within`]); the loops check it ([`expired`]) and give
//! up, and the plan fails with "stopped at the deadline". A thread-local, because the search runs on one
//! thread from start to end and the pure functions keep their signatures; nothing is set outside [`within`].

use std::{cell::Cell, time::Instant};

thread_local! {
    static DEADLINE: Cell<Option<Instant>> = const { Cell::new(None) };
}

/// Runs `f` with `deadline` as the search's time limit on this thread (the previous limit is restored).
pub fn within<T>(deadline: Instant, f: impl FnOnce() -> T) -> T {
    let previous = DEADLINE.with(|d| d.replace(Some(deadline)));
    let out = f();
    DEADLINE.with(|d| d.set(previous));
    out
}

/// Whether this thread's time limit has passed (never without one).
pub fn expired() -> bool {
    DEADLINE.with(|d| d.get()).is_some_and(|t| Instant::now() >= t)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn the_limit_holds_only_inside() {
        assert!(!expired());
        within(Instant::now(), || assert!(expired()));
        within(Instant::now() + Duration::from_secs(60), || assert!(!expired()));
        assert!(!expired());
    }
}
