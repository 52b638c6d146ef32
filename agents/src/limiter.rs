//! The update-to-data ratio of a run: one [`RateLimiter`] that the single-process trainer and
//! the learner process both ask (the learner's writer on the inserting side, its trainer thread on
//! the updating side).

use serde::{Deserialize, Serialize};

/// The update-to-data ratio, as in DeepMind's Reverb rate limiter (`SampleToInsertRatio`): every
/// transition that lands in the replay once it holds `min_size` (that one included) earns `ratio`
/// updates, and an update spends one. What is earned is counted in whole transitions and the
/// updates owed are worked out from the counts, so it does not depend on how the inserts were
/// grouped: the single-process trainer (a step of its games at a time) and the learner process
/// (an actor's batch at a time) earn the same updates from the same transitions, whatever the
/// number of actors. It governs both sides, as Reverb's does: the updating side spends what is
/// earned ([`RateLimiter::try_update`]), and the inserting side asks
/// [`RateLimiter::insert_allowed`] before it takes more, so that no more than `max_owed` updates
/// are ever owed (the learner's writer: its actors then wait for acknowledgements). In one thread
/// (the single-process trainer) inserts and updates alternate and nothing is held back;
/// [`RateLimiter::owed`] says how far the updates are behind.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RateLimiter {
    ratio: f64,
    min_size: usize,
    /// Transitions inserted once the replay held `min_size`.
    earning: u64,
    /// Updates taken.
    spent: u64,
    /// Most updates owed before [`RateLimiter::insert_allowed`] says no (`f64::INFINITY`: never).
    #[serde(default = "unbounded")]
    max_owed: f64,
    /// Transitions acknowledged to their senders and not inserted yet (the learner's writer).
    #[serde(default)]
    pending: u64,
    /// The replay's size at the last insert.
    #[serde(default)]
    size: usize,
}

fn unbounded() -> f64 {
    f64::INFINITY
}

impl RateLimiter {
    /// `ratio` updates per inserted transition once the replay holds `min_size`; inserts are
    /// never held back ([`RateLimiter::with_max_owed`] bounds them).
    pub fn new(ratio: f64, min_size: usize) -> Self {
        Self {
            ratio,
            min_size,
            earning: 0,
            spent: 0,
            max_owed: f64::INFINITY,
            pending: 0,
            size: 0,
        }
    }

    /// Holds inserts back while more than `max_owed` updates would be owed
    /// ([`RateLimiter::insert_allowed`]).
    pub fn with_max_owed(mut self, max_owed: f64) -> Self {
        self.max_owed = max_owed;
        self
    }

    /// `n` transitions were inserted; the replay now holds `size`. Those of them that brought it
    /// to `min_size` or found it there earn (all of them once the replay is full: it stays full).
    /// Inserts that earn nothing need not be told (a learner refilling its replay from the log
    /// of updates it has done): the size says where the replay was.
    pub fn inserted(&mut self, n: usize, size: usize) {
        let before = self.size.max(size.saturating_sub(n));
        let below_min = n.min(self.min_size.saturating_sub(before + 1));
        self.earning += (n - below_min) as u64;
        self.size = self.size.max(size);
        self.pending = self.pending.saturating_sub(n as u64);
    }

    /// `n` transitions were taken from a sender (acknowledged) and will be inserted later: the
    /// inserting side's half of the limiter, which the learner's writer asks before it takes
    /// more ([`RateLimiter::insert_allowed`]).
    pub fn acknowledged(&mut self, n: u64) {
        self.pending += n;
    }

    /// Whether `extra` more transitions may be taken: the updates owed once they and those
    /// taken before ([`RateLimiter::acknowledged`]) are inserted stay at most `max_owed`.
    /// Counted from what was taken, not from what has been inserted, so a burst is held back
    /// before it is taken.
    pub fn insert_allowed(&self, extra: u64) -> bool {
        let coming = self.pending + extra;
        let before_min = self.min_size.saturating_sub(self.size + 1) as u64;
        let earning = coming.saturating_sub(before_min);
        self.owed_with(earning) <= self.max_owed
    }

    /// Takes one update if one is earned.
    pub fn try_update(&mut self) -> bool {
        if self.owed() >= 1.0 {
            self.spent += 1;
            true
        } else {
            false
        }
    }

    /// Updates earned and not done yet.
    pub fn owed(&self) -> f64 {
        self.owed_with(0)
    }

    /// Updates owed once `more` earning transitions are inserted.
    fn owed_with(&self, more: u64) -> f64 {
        (self.earning + more) as f64 * self.ratio - self.spent as f64
    }

    /// The replay size below which nothing is earned.
    pub fn min_size(&self) -> usize {
        self.min_size
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_rate_limiter_earns_from_the_transition_that_reaches_its_minimum_size_ratio_updates_each()
    {
        let mut sut = RateLimiter::new(0.25, 100);
        sut.inserted(80, 80);
        assert!(
            !sut.try_update(),
            "below the minimum size nothing is earned"
        );
        // The 100th transition is the first to earn: of the 20 that bring it from 81 to 100,
        // one.
        sut.inserted(20, 100);
        assert_eq!(sut.owed(), 0.25);
        sut.inserted(19, 119);
        let mut n = 0;
        while sut.try_update() {
            n += 1;
        }
        assert_eq!(n, 5, "20 earning transitions at 0.25 earn 5 updates");
        // Many small inserts from several actors earn the same as one large one.
        for s in 0..40 {
            sut.inserted(1, 120 + s);
        }
        let mut m = 0;
        while sut.try_update() {
            m += 1;
        }
        assert_eq!(m, 10);
        assert!(sut.owed() < 1.0);
    }

    #[test]
    fn what_is_earned_does_not_depend_on_how_the_inserts_were_grouped() {
        // 0.1 is not a binary fraction: summing it per insert would round differently for
        // different groupings; counting whole transitions does not.
        let (mut one, mut many) = (RateLimiter::new(0.1, 50), RateLimiter::new(0.1, 50));
        let mut updates = (0, 0);
        let mut size = 0;
        for group in [7usize, 13, 1, 29, 3, 17, 30] {
            size += group;
            one.inserted(group, size);
            for k in (size - group + 1)..=size {
                many.inserted(1, k);
            }
            while one.try_update() {
                updates.0 += 1;
            }
            while many.try_update() {
                updates.1 += 1;
            }
            assert_eq!(updates.0, updates.1, "after {size} transitions");
        }
        // Transitions 50..=100 earn: 51 at 0.1, 5 updates.
        assert_eq!(updates.0, 5);
        // A full replay stays full: every transition earns.
        let mut full = RateLimiter::new(1.0, 10);
        full.inserted(10, 10);
        full.inserted(4, 10);
        assert_eq!(full.owed(), 5.0);
    }

    #[test]
    fn the_inserting_side_is_held_back_once_what_it_took_would_owe_more_than_max_owed() {
        // 0.5 updates a transition from the 100th on, at most 10 owed.
        let mut sut = RateLimiter::new(0.5, 100).with_max_owed(10.0);
        // The first 99 transitions earn nothing: 99 may come at once, and 20 more (10 updates)
        // on top of them.
        assert!(sut.insert_allowed(119));
        assert!(!sut.insert_allowed(120));
        sut.acknowledged(110);
        // Taken, not inserted yet: 11 earning transitions are on their way, 5.5 updates.
        assert!(sut.insert_allowed(9));
        assert!(!sut.insert_allowed(10));
        // Inserted: 11 earned, 5.5 owed; 9 more may come.
        sut.inserted(110, 110);
        assert_eq!(sut.owed(), 5.5);
        assert!(sut.insert_allowed(9) && !sut.insert_allowed(10));
        while sut.try_update() {}
        // Updates done free room again: 0.5 owed, 19 more.
        assert!(sut.insert_allowed(19) && !sut.insert_allowed(20));
        // The single-process trainer's limiter never holds an insert back.
        let free = RateLimiter::new(0.5, 0);
        assert!(free.insert_allowed(u64::MAX / 4));
    }
}
