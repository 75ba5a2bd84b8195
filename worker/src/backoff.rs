//! Capped exponential backoff with jitter: a thousand workers that lost their coordinator at
//! the same moment must not come back in lockstep.

use std::time::Duration;

/// Delays that double from `first` up to `cap`, each drawn uniformly from its upper half
/// ("equal jitter"), so that retries spread out but never shrink below half the schedule.
pub struct Backoff {
    first: Duration,
    next: Duration,
    cap: Duration,
    /// xorshift state, seeded per process and per backoff.
    rng: u64,
}

impl Backoff {
    pub fn new(first: Duration, cap: Duration) -> Self {
        let seed = std::process::id() as u64
            ^ std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_nanos() as u64);
        Self::seeded(first, cap, seed)
    }

    /// A backoff with a fixed seed (tests).
    pub fn seeded(first: Duration, cap: Duration, seed: u64) -> Self {
        Backoff {
            first: first.min(cap),
            next: first.min(cap),
            cap,
            rng: seed | 1,
        }
    }

    /// The next delay: in [d/2, d] for the schedule's d, which then doubles (up to `cap`).
    pub fn next_delay(&mut self) -> Duration {
        self.rng ^= self.rng << 13;
        self.rng ^= self.rng >> 7;
        self.rng ^= self.rng << 17;
        let u = (self.rng >> 11) as f64 / (1u64 << 53) as f64;
        let d = self.next;
        self.next = (self.next * 2).min(self.cap);
        d.mul_f64(0.5 + 0.5 * u)
    }

    /// Back to the first delay after a success.
    pub fn reset(&mut self) {
        self.next = self.first;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn delays_double_up_to_the_cap_within_their_jitter() {
        let (first, cap) = (Duration::from_millis(100), Duration::from_secs(10));
        let mut b = Backoff::seeded(first, cap, 7);
        let mut schedule = first;
        for _ in 0..12 {
            let d = b.next_delay();
            assert!(
                d >= schedule / 2 && d <= schedule,
                "{d:?} outside [{:?}, {schedule:?}]",
                schedule / 2
            );
            schedule = (schedule * 2).min(cap);
        }
        assert!(b.next_delay() <= cap);
        b.reset();
        assert!(b.next_delay() <= first);
    }

    #[test]
    fn two_workers_do_not_retry_in_lockstep() {
        let (first, cap) = (Duration::from_millis(100), Duration::from_secs(10));
        let (mut a, mut b) = (
            Backoff::seeded(first, cap, 1),
            Backoff::seeded(first, cap, 2),
        );
        let differ = (0..8).filter(|_| a.next_delay() != b.next_delay()).count();
        assert!(differ >= 7, "{differ}");
    }
}
