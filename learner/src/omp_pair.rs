//! Two independent pieces of libtorch work at once, one on each of libtorch's two OpenMP
//! threads ([`run_pair`]).
//!
//! Why: at batch 256 about 40% of a TD7 update is serial work on the calling thread (op
//! dispatch, autograd bookkeeping, small element-wise ops below libtorch's parallel grain), and
//! libtorch's second OpenMP thread spin-waits through it. Two parts of an update that do not
//! depend on each other (TD7's encoder step and its no-grad target computation) can instead
//! run side by side, each single-threaded, so the serial parts overlap.
//!
//! How: the pair runs inside one OpenMP parallel region of libtorch's own runtime
//! (`GOMP_parallel` of the libgomp libtorch loaded, found with `dlsym`), thread 0 running the
//! first closure and thread 1 the second. Inside a parallel region libtorch's `parallel_for`,
//! MKL and oneDNN run single-threaded (nested parallelism is off), so no thread is added and
//! the worker that would otherwise spin does the work. Using a new OS thread instead would put
//! three busy threads on two cores while the idle OpenMP worker keeps spinning.
//!
//! Where the runtime is not GNU OpenMP (no `GOMP_parallel` symbol), the team has one thread,
//! or the caller is already inside a parallel region, the two closures run one after the
//! other on the calling thread, with the caller's thread count. The two ways may round
//! differently (single- against multi-threaded kernels), so a caller whose results must be
//! reproducible takes the same way every time for a given setting, as TD7 does
//! (`pair_stages`); Adam's element-wise update is the same either way.

use std::any::Any;
use std::ffi::{c_int, c_uint, c_void};
use std::panic::{catch_unwind, resume_unwind, AssertUnwindSafe};
use std::sync::{Mutex, OnceLock};

type GompParallel = unsafe extern "C" fn(extern "C" fn(*mut c_void), *mut c_void, c_uint, c_uint);
type OmpInt = unsafe extern "C" fn() -> c_int;

/// The OpenMP entry points of the loaded runtime.
#[derive(Clone, Copy)]
struct Omp {
    parallel: GompParallel,
    thread_num: OmpInt,
    num_threads: OmpInt,
    in_parallel: OmpInt,
}

fn omp() -> Option<Omp> {
    static OMP: OnceLock<Option<Omp>> = OnceLock::new();
    *OMP.get_or_init(|| {
        let sym = |name: &std::ffi::CStr| {
            // SAFETY: dlsym with RTLD_DEFAULT only looks a name up in the loaded objects.
            let p = unsafe { libc::dlsym(libc::RTLD_DEFAULT, name.as_ptr()) };
            (!p.is_null()).then_some(p)
        };
        let parallel = sym(c"GOMP_parallel")?;
        let thread_num = sym(c"omp_get_thread_num")?;
        let num_threads = sym(c"omp_get_num_threads")?;
        let in_parallel = sym(c"omp_in_parallel")?;
        // SAFETY: these are the libgomp entry points of these names, whose C signatures are
        // `void GOMP_parallel(void (*)(void *), void *, unsigned, unsigned)` and
        // `int omp_…(void)`.
        unsafe {
            Some(Omp {
                parallel: std::mem::transmute::<*mut c_void, GompParallel>(parallel),
                thread_num: std::mem::transmute::<*mut c_void, OmpInt>(thread_num),
                num_threads: std::mem::transmute::<*mut c_void, OmpInt>(num_threads),
                in_parallel: std::mem::transmute::<*mut c_void, OmpInt>(in_parallel),
            })
        }
    })
}

/// What the threads of the region see. `first` is only ever run by thread 0, which OpenMP
/// makes the thread that opened the region (the caller of [`run_pair`]), so it need not be
/// `Send`; `second` may run on the other thread.
struct Region<'a> {
    omp: Omp,
    first: Mutex<Option<Box<dyn FnOnce() + 'a>>>,
    second: Mutex<Option<Box<dyn FnOnce() + Send + 'a>>>,
    panic: Mutex<Option<Box<dyn Any + Send>>>,
}

impl Region<'_> {
    fn run<F: FnOnce() + ?Sized>(&self, task: Option<Box<F>>) {
        if let Some(task) = task {
            if let Err(p) = catch_unwind(AssertUnwindSafe(task)) {
                *self.panic.lock().unwrap_or_else(|e| e.into_inner()) = Some(p);
            }
        }
    }

    fn take_first(&self) -> Option<Box<dyn FnOnce() + '_>> {
        self.first.lock().unwrap_or_else(|e| e.into_inner()).take()
    }

    fn take_second(&self) -> Option<Box<dyn FnOnce() + Send + '_>> {
        self.second.lock().unwrap_or_else(|e| e.into_inner()).take()
    }
}

extern "C" fn region_body(data: *mut c_void) {
    // SAFETY: `data` is the `Region` that `run_pair` keeps alive until GOMP_parallel returns.
    let region = unsafe { &*(data as *const Region<'_>) };
    // SAFETY: plain OpenMP queries, called inside the region.
    let (me, team) = unsafe { ((region.omp.thread_num)(), (region.omp.num_threads)()) };
    match me {
        0 => {
            region.run(region.take_first());
            if team < 2 {
                region.run(region.take_second());
            }
        }
        1 => region.run(region.take_second()),
        _ => {}
    }
}

/// Whether [`run_pair`] runs its closures in parallel here.
pub(crate) fn pair_available() -> bool {
    // SAFETY: a plain OpenMP query.
    omp().is_some_and(|o| unsafe { (o.in_parallel)() } == 0)
}

/// Runs `a` and `b` at once, each on its own thread of a two-thread OpenMP team (`a` on the
/// calling thread), and returns both results; libtorch work inside each runs single-threaded. Falls back to `a` then `b` on
/// the calling thread where that is not possible (see the module doc). A panic in either is
/// resumed here after both have finished.
pub(crate) fn run_pair<A, B, RA, RB>(a: A, b: B) -> (RA, RB)
where
    A: FnOnce() -> RA,
    B: FnOnce() -> RB + Send,
    RB: Send,
{
    let Some(omp) = omp().filter(|_| pair_available()) else {
        let ra = a();
        return (ra, b());
    };
    let (mut ra, mut rb) = (None, None);
    {
        let (slot_a, slot_b) = (&mut ra, &mut rb);
        let region = Region {
            omp,
            first: Mutex::new(Some(Box::new(move || *slot_a = Some(a())))),
            second: Mutex::new(Some(Box::new(move || *slot_b = Some(b())))),
            panic: Mutex::new(None),
        };
        // SAFETY: `region_body` only reads `region` through the pointer, which outlives the
        // call (GOMP_parallel returns after every thread of the team has left the body);
        // panics are caught inside the body and never unwind through the C frames.
        unsafe {
            (omp.parallel)(
                region_body,
                &region as *const Region<'_> as *mut c_void,
                2,
                0,
            );
        }
        if let Some(p) = region.panic.into_inner().unwrap_or_else(|e| e.into_inner()) {
            resume_unwind(p);
        }
    }
    (
        ra.expect("the first closure ran"),
        rb.expect("the second closure ran"),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind, Tensor};

    #[test]
    fn both_closures_run_on_two_threads_and_return_their_values() {
        let opts = (Kind::Float, Device::Cpu);
        let x = Tensor::ones([64, 64], opts);
        let y = x.shallow_clone() * 2.0;
        let (sx, sy) = run_pair(
            move || {
                (
                    x.mm(&x).sum(Kind::Float).double_value(&[]),
                    std::thread::current().id(),
                )
            },
            move || {
                (
                    y.mm(&y).sum(Kind::Float).double_value(&[]),
                    std::thread::current().id(),
                )
            },
        );
        assert_eq!(sx.0, 64.0 * 64.0 * 64.0);
        assert_eq!(sy.0, 4.0 * 64.0 * 64.0 * 64.0);
        if pair_available() {
            assert_ne!(sx.1, sy.1, "the pair ran on one thread");
        }
    }

    #[test]
    fn a_panic_in_one_closure_reaches_the_caller() {
        let r = catch_unwind(|| run_pair(|| 1, || panic!("second failed")));
        let msg = r.unwrap_err();
        assert_eq!(msg.downcast_ref::<&str>(), Some(&"second failed"));
    }
}
