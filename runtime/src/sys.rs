//! Every libc call of the runtime: the clock, signals, thread priority, the stage child's
//! setup between fork and exec, the page size, and the immutable flag of the soak's read-only
//! fault. Each function is safe to call; the `unsafe` blocks and their reasons stay here.

use std::io;
use std::path::Path;

/// CLOCK_MONOTONIC in nanoseconds: the same clock in every process of the machine (ingest
/// stamps frames with it, every stage measures input ages and heartbeats against it).
pub fn monotonic_ns() -> i64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes into the timespec we own.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec * 1_000_000_000 + ts.tv_nsec
}

/// The size of a memory page in bytes.
pub fn page_size() -> u64 {
    // SAFETY: sysconf has no preconditions.
    let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) };
    page.max(1) as u64
}

/// The signals the runtime sends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Signal {
    Term,
    Kill,
    Stop,
    Cont,
}

impl Signal {
    fn raw(self) -> libc::c_int {
        match self {
            Signal::Term => libc::SIGTERM,
            Signal::Kill => libc::SIGKILL,
            Signal::Stop => libc::SIGSTOP,
            Signal::Cont => libc::SIGCONT,
        }
    }
}

/// Sends `signal` to process `pid`.
pub fn send_signal(pid: i32, signal: Signal) -> io::Result<()> {
    // SAFETY: kill(2) has no memory preconditions; the worst case is ESRCH or EPERM.
    match unsafe { libc::kill(pid, signal.raw()) } {
        0 => Ok(()),
        _ => Err(io::Error::last_os_error()),
    }
}

/// Whether a process with this pid exists.
pub fn pid_alive(pid: u64) -> bool {
    // SAFETY: signal 0 only checks that the process exists.
    pid > 0 && pid <= i32::MAX as u64 && unsafe { libc::kill(pid as i32, 0) } == 0
}

/// Whether this process runs as root.
pub fn is_root() -> bool {
    // SAFETY: geteuid(2) has no preconditions.
    unsafe { libc::geteuid() == 0 }
}

/// The number of CPUs a CPU set can name (`[stages.X] cpus` must be below it).
pub const CPU_SETSIZE: usize = libc::CPU_SETSIZE as usize;

/// Raises the calling thread's nice value by `by` (capped at 19; Linux nice values are per
/// thread). Relative, so a thread started under `nice` stays below its own process, and a root
/// process never ends up *above* it. Returns the nice value it had.
pub fn lower_this_threads_priority(by: i32) -> io::Result<i32> {
    // SAFETY: gettid has no arguments; getpriority/setpriority on our own thread id read and
    // change only its nice value; errno is cleared first because -1 is a valid priority.
    unsafe {
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        *libc::__errno_location() = 0;
        let now = libc::getpriority(libc::PRIO_PROCESS, tid);
        if now == -1 && *libc::__errno_location() != 0 {
            return Err(io::Error::last_os_error());
        }
        if libc::setpriority(libc::PRIO_PROCESS, tid, (now + by).min(19)) != 0 {
            return Err(io::Error::last_os_error());
        }
        Ok(now)
    }
}

/// Makes `command`'s child stop (SIGTERM) when the process that spawns it (`parent`, our
/// pid) dies, even by SIGKILL; refuse to start if the parent died before that took effect; and
/// pin the child to `cpus` (any CPU when empty).
pub fn bind_child_to_parent(command: &mut std::process::Command, parent: u32, cpus: Vec<usize>) {
    use std::os::unix::process::CommandExt;
    // SAFETY: between fork and exec only async-signal-safe calls: prctl(2), getppid(2) and
    // sched_setaffinity(2) on the child itself, on a cpu_set_t built on the stack; the
    // error values are made from raw OS codes (no allocation).
    unsafe {
        command.pre_exec(move || {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            // If the parent died between fork and prctl, the signal never comes: don't start.
            if libc::getppid() as u32 != parent {
                return Err(io::Error::from_raw_os_error(libc::ESRCH));
            }
            if !cpus.is_empty() {
                let mut set: libc::cpu_set_t = std::mem::zeroed();
                for &c in &cpus {
                    libc::CPU_SET(c, &mut set);
                }
                if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
                    return Err(io::Error::last_os_error());
                }
            }
            Ok(())
        });
    }
}

/// The immutable flag (`chattr +i`): the only way to make a folder read-only for root.
const FS_IMMUTABLE_FL: libc::c_int = 0x10;

/// Sets or clears the immutable flag of `dir` (root only; FS_IOC_GETFLAGS/SETFLAGS).
pub fn set_immutable(dir: &Path, on: bool) -> io::Result<()> {
    let f = std::fs::File::open(dir)?;
    let fd = std::os::fd::AsRawFd::as_raw_fd(&f);
    let mut flags: libc::c_int = 0;
    // SAFETY: FS_IOC_GETFLAGS/SETFLAGS read and write one int through a valid pointer, on
    // an fd we own for the duration of the call.
    unsafe {
        if libc::ioctl(fd, libc::FS_IOC_GETFLAGS, &mut flags) != 0 {
            return Err(io::Error::last_os_error());
        }
        flags = if on { flags | FS_IMMUTABLE_FL } else { flags & !FS_IMMUTABLE_FL };
        if libc::ioctl(fd, libc::FS_IOC_SETFLAGS, &flags) != 0 {
            return Err(io::Error::last_os_error());
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The clock is monotonic and in nanoseconds (a seconds/ns mix-up makes every input age
    /// and heartbeat wrong by 1e9).
    #[test]
    fn the_monotonic_clock_counts_nanoseconds_forward() {
        let a = monotonic_ns();
        std::thread::sleep(std::time::Duration::from_millis(20));
        let b = monotonic_ns();
        assert!(b - a >= 20_000_000, "{a} -> {b}");
    }

    /// pid_alive answers for this process and not for a pid that cannot exist.
    #[test]
    fn pid_alive_tells_a_live_process_from_none() {
        assert!(pid_alive(u64::from(std::process::id())));
        assert!(!pid_alive(0));
        assert!(!pid_alive(u64::MAX));
    }

    /// A signal to a pid that does not exist is an error, not a panic or a silent success.
    #[test]
    fn a_signal_to_no_process_is_an_error() {
        let e = send_signal(i32::MAX, Signal::Cont).unwrap_err();
        assert_eq!(e.raw_os_error(), Some(libc::ESRCH));
    }
}
