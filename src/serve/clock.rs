//! What a planner pool knows about its own speed: the measured duration of a batch by size (an exponential
//! moving average) and when each worker's running batch should end. Admission asks it whether a request can
//! still be answered before its deadline given the queue ahead; batch formation asks it whether a batch can
//! finish before its members' deadlines. Before anything is measured it knows nothing and refuses nothing.

use std::{
    sync::Mutex,
    time::{Duration, Instant},
};

/// Weight of a new sample in the moving average.
const EWMA_ALPHA: f64 = 0.3;
/// Margin on every estimate: the forecast is refused a little early rather than answered a little late.
const SAFETY: f64 = 1.1;
/// Mean absolute deviations added to the mean (batch times spread under CPU contention).
const SPREAD: f64 = 2.0;

#[derive(Debug, Default)]
struct State {
    /// Seconds per batch, by size - 1.
    by_size: Vec<Option<f64>>,
    /// Mean absolute deviation of those, by size - 1.
    spread: Vec<f64>,
    /// Whether that figure is only a first batch's (one-time costs included), to be replaced outright.
    provisional: Vec<bool>,
    /// When each worker's running batch is expected to end (`None`: idle).
    busy_until: Vec<Option<Instant>>,
}

/// The pool's speed, shared by the batcher, the workers and admission.
#[derive(Debug)]
pub struct BatchClock {
    state: Mutex<State>,
    max_batch_size: usize,
}

/// What admission concludes for a request with a given deadline.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Forecast {
    /// It should be answered in time (or nothing is measured yet).
    InTime,
    /// Even alone on an idle worker it cannot finish in time.
    Impossible,
    /// The queue ahead makes it late; a request with the same budget fits again after this long.
    Late(Duration),
}

impl BatchClock {
    /// A clock for `workers` workers running batches of up to `max_batch_size`.
    pub fn new(workers: usize, max_batch_size: usize) -> Self {
        let b = max_batch_size.max(1);
        let state = State {
            by_size: vec![None; b],
            spread: vec![0.0; b],
            provisional: vec![false; b],
            busy_until: vec![None; workers.max(1)],
        };
        Self { state: Mutex::new(state), max_batch_size: max_batch_size.max(1) }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        // a poisoned lock only means a panic elsewhere mid-update of plain numbers: keep going
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Records that a batch of `n` took `took`.
    pub fn record(&self, n: usize, took: Duration) {
        let mut s = self.lock();
        let i = n.clamp(1, self.max_batch_size) - 1;
        let x = took.as_secs_f64();
        s.by_size[i] = Some(match s.by_size[i] {
            Some(old) if !s.provisional[i] => {
                s.spread[i] += EWMA_ALPHA * ((x - old).abs() - s.spread[i]);
                old + EWMA_ALPHA * (x - old)
            }
            _ => x,
        });
        s.provisional[i] = false;
    }

    /// Records a worker's first batch (the warm-up: one-time costs included) as an upper bound until a real
    /// measurement of that size replaces it; a fresh server can then already refuse what it cannot serve.
    pub fn record_first(&self, n: usize, took: Duration) {
        let mut s = self.lock();
        let i = n.clamp(1, self.max_batch_size) - 1;
        if s.by_size[i].is_none() {
            s.by_size[i] = Some(took.as_secs_f64());
            s.provisional[i] = true;
        }
    }

    /// The expected duration of a batch of `n` (with the safety margin): measured for that size, else the
    /// nearest larger measured size (an upper bound), else the largest smaller one scaled linearly.
    pub fn estimate(&self, n: usize) -> Option<Duration> {
        let s = self.lock();
        Self::estimate_in(&s, n, self.max_batch_size)
    }

    fn estimate_in(s: &State, n: usize, max: usize) -> Option<Duration> {
        let n = n.clamp(1, max);
        let with_spread = |i: usize| s.by_size[i].map(|t| t + SPREAD * s.spread[i]);
        let secs = with_spread(n - 1).or_else(|| (n..max).find_map(with_spread)).or_else(|| {
            let (m, t) = (0..n - 1).rev().find_map(|i| with_spread(i).map(|t| (i + 1, t)))?;
            Some(t * n as f64 / m as f64)
        })?;
        Some(Duration::from_secs_f64(secs * SAFETY))
    }

    /// Marks `worker` busy with a batch of `n` from now.
    pub fn started(&self, worker: usize, n: usize) {
        let mut s = self.lock();
        let until = Self::estimate_in(&s, n, self.max_batch_size).map(|d| Instant::now() + d);
        if let Some(slot) = s.busy_until.get_mut(worker) {
            *slot = until.or(Some(Instant::now()));
        }
    }

    /// Marks `worker` idle.
    pub fn finished(&self, worker: usize) {
        if let Some(slot) = self.lock().busy_until.get_mut(worker) {
            *slot = None;
        }
    }

    /// Whether a request with `deadline`, behind `queued` others, should be answered in time: the earliest
    /// worker frees up, the queue ahead runs in full batches spread over the workers, then its own batch.
    pub fn forecast(&self, queued: usize, deadline: Instant) -> Forecast {
        let s = self.lock();
        let now = Instant::now();
        let b = self.max_batch_size;
        let (Some(one), Some(full)) = (Self::estimate_in(&s, 1, b), Self::estimate_in(&s, b, b)) else {
            return Forecast::InTime;
        };
        if now + one > deadline {
            return Forecast::Impossible;
        }
        let workers = s.busy_until.len();
        let free_at = s.busy_until.iter().map(|u| u.map_or(now, |t| t.max(now))).min().unwrap_or(now);
        let rounds = queued / (b * workers);
        let own = Self::estimate_in(&s, (queued % b) + 1, b).unwrap_or(full);
        let done = free_at + full * rounds as u32 + own;
        if done <= deadline { Forecast::InTime } else { Forecast::Late(done - deadline) }
    }

    /// How long the queue ahead takes to drain (for the Retry-After of a full queue).
    pub fn drain_time(&self, queued: usize) -> Option<Duration> {
        let s = self.lock();
        let b = self.max_batch_size;
        let full = Self::estimate_in(&s, b, b)?;
        let rounds = queued.div_ceil(b * s.busy_until.len());
        Some(full * rounds as u32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn estimates_come_from_the_nearest_measured_size() {
        let c = BatchClock::new(1, 8);
        assert_eq!(c.estimate(1), None);
        assert_eq!(c.forecast(100, Instant::now()), Forecast::InTime, "nothing measured: refuse nothing");
        c.record(2, Duration::from_millis(100));
        let ms = |d: Option<Duration>| d.unwrap().as_secs_f64() * 1e3;
        assert!((ms(c.estimate(1)) - 110.0).abs() < 1e-6, "a larger measured size bounds a smaller one");
        assert!((ms(c.estimate(4)) - 220.0).abs() < 1e-6, "a smaller one scales linearly");
        c.record(2, Duration::from_millis(200));
        // mean 130 ms, spread 0.3 * 100 = 30 ms: (130 + 2 * 30) * 1.1
        assert!((ms(c.estimate(2)) - 190.0 * 1.1).abs() < 1e-6, "moving average plus spread: {}", ms(c.estimate(2)));
    }

    #[test]
    fn a_first_batch_is_replaced_by_the_first_real_one() {
        let c = BatchClock::new(1, 4);
        c.record_first(1, Duration::from_secs(2));
        assert_eq!(c.estimate(1), Some(Duration::from_secs_f64(2.2)));
        c.record(1, Duration::from_millis(100));
        assert_eq!(c.estimate(1), Some(Duration::from_secs_f64(0.11)));
    }

    #[test]
    fn forecasts_account_for_the_queue_ahead() {
        let c = BatchClock::new(1, 4);
        for n in 1..=4 {
            c.record(n, Duration::from_millis(100 * n as u64));
        }
        let now = Instant::now();
        // alone: 110 ms
        assert_eq!(c.forecast(0, now + Duration::from_millis(200)), Forecast::InTime);
        assert_eq!(c.forecast(0, now + Duration::from_millis(50)), Forecast::Impossible);
        // 8 ahead: two full batches (2 x 440 ms) and its own (110 ms) = 990 ms
        match c.forecast(8, now + Duration::from_millis(500)) {
            Forecast::Late(d) => assert!(d > Duration::from_millis(450) && d < Duration::from_millis(520), "{d:?}"),
            other => panic!("{other:?}"),
        }
        assert_eq!(c.forecast(8, now + Duration::from_millis(1200)), Forecast::InTime);
        // a busy worker delays everything by its remaining batch
        c.started(0, 4);
        assert!(matches!(c.forecast(0, now + Duration::from_millis(300)), Forecast::Late(_)));
        c.finished(0);
        assert_eq!(c.forecast(0, now + Duration::from_millis(300)), Forecast::InTime);
        assert_eq!(c.drain_time(8), Some(Duration::from_millis(880)));
    }
}
