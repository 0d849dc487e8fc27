//! Cooperative cancellation. A caller that wants to stop a long computation
//! (the Python bindings, on Ctrl-C) installs a flag for the thread doing the
//! work and raises it; every iterative loop calls [`check`] once per
//! iteration and stops with [`Error::Interrupted`]. Without a flag installed,
//! `check` always passes, so plain Rust callers see no difference.

use crate::error::{Error, Result};
use std::cell::RefCell;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// The flag a caller raises to ask the work to stop.
pub type StopFlag = Arc<AtomicBool>;

thread_local! {
    static FLAG: RefCell<Option<StopFlag>> = const { RefCell::new(None) };
}

/// Run `f` on this thread with `flag` installed (and the previous one
/// restored afterwards).
pub fn with_flag<T>(flag: Option<StopFlag>, f: impl FnOnce() -> T) -> T {
    let previous = FLAG.with(|cell| cell.replace(flag));
    let out = f();
    FLAG.with(|cell| *cell.borrow_mut() = previous);
    out
}

/// The flag installed on this thread, to hand to worker threads.
pub fn current() -> Option<StopFlag> {
    FLAG.with(|cell| cell.borrow().clone())
}

/// True once the flag installed on this thread is raised.
pub fn requested() -> bool {
    FLAG.with(|cell| cell.borrow().as_ref().is_some_and(|f| f.load(Ordering::Relaxed)))
}

/// `Err(Error::Interrupted)` once the installed flag is raised.
pub fn check() -> Result<()> {
    if requested() {
        Err(Error::Interrupted)
    } else {
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_raised_flag_stops_only_where_it_is_installed() {
        assert!(check().is_ok());
        let flag: StopFlag = Arc::default();
        with_flag(Some(flag.clone()), || {
            assert!(check().is_ok());
            flag.store(true, Ordering::Relaxed);
            assert_eq!(check(), Err(Error::Interrupted));
            let inner = current();
            std::thread::spawn(move || {
                assert!(check().is_ok(), "another thread has no flag");
                with_flag(inner, || assert!(check().is_err()));
            })
            .join()
            .unwrap();
        });
        assert!(check().is_ok(), "the flag is removed afterwards");
    }
}
