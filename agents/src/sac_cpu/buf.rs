//! The CPU path's buffers: a per-thread pool of the sizes an update allocates.

thread_local! {
    /// Buffers of this thread's earlier updates.
    static POOL: std::cell::RefCell<Vec<Vec<f32>>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Buffers a thread's pool keeps at most (an update holds a few dozen at once); a full pool
/// lets its oldest go, so buffers of a batch size no longer used do not keep the new ones out.
pub(super) const MAX_POOLED: usize = 64;

/// A buffer of numbers from this thread's pool: an update allocates the same few dozen sizes
/// each time, and zeroing (or faulting in) their megabytes anew was about a tenth of the
/// update in a `perf` profile at the time (not kept). Given back when dropped; the pool keeps what one update holds at once.
#[derive(Debug)]
pub(crate) struct Buf(Vec<f32>);

/// A buffer of `len` numbers holding whatever its last user left: for what is written whole
/// before it is read.
pub(super) fn scratch(len: usize) -> Buf {
    POOL.with_borrow_mut(|pool| match pool.iter().position(|v| v.len() == len) {
        Some(i) => Buf(pool.swap_remove(i)),
        None => Buf(vec![0.0; len]),
    })
}

/// A buffer of `len` zeros, for what is added to.
pub(super) fn zeroed(len: usize) -> Buf {
    let mut b = scratch(len);
    b.0.fill(0.0);
    b
}

impl Drop for Buf {
    fn drop(&mut self) {
        let v = std::mem::take(&mut self.0);
        if v.len() >= 1024 {
            POOL.with_borrow_mut(|pool| {
                if pool.len() >= MAX_POOLED {
                    pool.remove(0);
                }
                pool.push(v);
            });
        }
    }
}

impl std::ops::Deref for Buf {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        &self.0
    }
}

impl std::ops::DerefMut for Buf {
    fn deref_mut(&mut self) -> &mut [f32] {
        &mut self.0
    }
}
