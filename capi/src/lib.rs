//! A C ABI over dstcalib's iceoryx2 0.10 transport (`capi/include/dstcalib_capi.h`), for
//! stacks written in C or C++: iceoryx2's own C bindings on crates.io are at 0.4 and cannot
//! talk to 0.10. Open a node on the pipeline's prefix and rig, open a scan or image
//! publisher, loan a sample, fill it in place (the payload is shared memory: no copy after
//! the caller's own write), send; read the latest extrinsic. Every call returns a status
//! code; `dstcalib_last_error` says what went wrong in words. A node and its handles belong
//! to the creating thread (`ipc::Service` is single-threaded: non-atomic reference counts):
//! one node per thread. No call panics across the ABI
//! (each body runs under `catch_unwind`), and every pointer is checked for NULL.

use dstcalib_ipc::{IpcNode, Loan, SlicePublisher, ValueSubscriber};
use ipc_schemas::{Extrinsic, ImageHeader, PointXYZI, ScanHeader, Stream, MAX_IMAGE_BYTES, MAX_SCAN_POINTS};
use std::cell::RefCell;
use std::ffi::{c_char, c_int, CStr, CString};
use std::mem::MaybeUninit;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::time::Duration;

pub const DSTCALIB_OK: c_int = 0;
/// `dstcalib_extrinsic_latest`: no new estimate since the last call.
pub const DSTCALIB_NO_DATA: c_int = 1;
pub const DSTCALIB_E_ARG: c_int = -1;
pub const DSTCALIB_E_IPC: c_int = -2;
/// A loan is already outstanding, or `send` without a loan.
pub const DSTCALIB_E_STATE: c_int = -3;
pub const DSTCALIB_E_PANIC: c_int = -4;
/// `dstcalib_wait_ms`: SIGINT/SIGTERM arrived.
pub const DSTCALIB_TERMINATE: c_int = 2;

thread_local! {
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

fn set_error(msg: impl Into<String>) {
    let s = msg.into().replace('\0', " ");
    LAST_ERROR.with(|e| *e.borrow_mut() = CString::new(s).unwrap_or_default());
}

fn guard(f: impl FnOnce() -> Result<c_int, (c_int, String)>) -> c_int {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(Ok(code)) => code,
        Ok(Err((code, msg))) => {
            set_error(msg);
            code
        }
        Err(_) => {
            set_error("internal error (a panic was caught at the C boundary)");
            DSTCALIB_E_PANIC
        }
    }
}

/// The error for the C side: the operation and iceoryx2's cause, in one string.
fn ipc_err(e: dstcalib_ipc::IpcError) -> (c_int, String) {
    (DSTCALIB_E_IPC, e.chain())
}

unsafe fn str_arg<'a>(p: *const c_char, what: &str) -> Result<&'a str, (c_int, String)> {
    if p.is_null() {
        return Err((DSTCALIB_E_ARG, format!("{what} is NULL")));
    }
    // SAFETY: the caller passes a NUL-terminated string (checked non-NULL above).
    unsafe { CStr::from_ptr(p) }.to_str().map_err(|_| (DSTCALIB_E_ARG, format!("{what} is not UTF-8")))
}

fn out_arg<T>(p: *mut T, what: &str) -> Result<(), (c_int, String)> {
    if p.is_null() {
        Err((DSTCALIB_E_ARG, format!("{what} is NULL")))
    } else {
        Ok(())
    }
}

/// The message of the last failed call on this thread (valid until the next call).
#[no_mangle]
pub extern "C" fn dstcalib_last_error() -> *const c_char {
    LAST_ERROR.with(|e| e.borrow().as_ptr())
}

/// Not Send/Sync (the iceoryx2 node inside is not): one thread per node, as the header says.
pub struct DstcalibNode(IpcNode);

/// Opens a node on the pipeline's iceoryx2 `prefix` (the deploy file's `[pipeline] prefix`)
/// and `rig` (services `dstcalib/<rig>/<stream>`). SIGINT/SIGTERM are handled by the node:
/// `dstcalib_wait_ms` reports them.
///
/// # Safety
/// `prefix`, `rig` and `name` are NUL-terminated strings; `out` points to writable storage.
#[no_mangle]
pub unsafe extern "C" fn dstcalib_node_create(
    prefix: *const c_char,
    rig: *const c_char,
    name: *const c_char,
    out: *mut *mut DstcalibNode,
) -> c_int {
    guard(|| {
        out_arg(out, "out")?;
        // SAFETY: the caller's contract.
        let (prefix, rig, name) = unsafe { (str_arg(prefix, "prefix")?, str_arg(rig, "rig")?, str_arg(name, "name")?) };
        let node = IpcNode::for_process(prefix, name, rig).map_err(ipc_err)?;
        // SAFETY: `out` is non-NULL and writable (caller's contract).
        unsafe { *out = Box::into_raw(Box::new(DstcalibNode(node))) };
        Ok(DSTCALIB_OK)
    })
}

/// Closes a node (NULL is ignored). Close its publishers and subscribers first.
///
/// # Safety
/// `node` came from `dstcalib_node_create` and is not used afterwards.
#[no_mangle]
pub unsafe extern "C" fn dstcalib_node_destroy(node: *mut DstcalibNode) {
    if !node.is_null() {
        // SAFETY: the caller's contract: a pointer from Box::into_raw, destroyed once.
        drop(unsafe { Box::from_raw(node) });
    }
}

/// Sleeps `ms` milliseconds: `DSTCALIB_OK`, or `DSTCALIB_TERMINATE` on SIGINT/SIGTERM.
///
/// # Safety
/// `node` is a live node.
#[no_mangle]
pub unsafe extern "C" fn dstcalib_wait_ms(node: *const DstcalibNode, ms: u32) -> c_int {
    guard(|| {
        // SAFETY: the caller's contract.
        let node = unsafe { node.as_ref() }.ok_or((DSTCALIB_E_ARG, "node is NULL".to_string()))?;
        Ok(match node.0.node.wait(Duration::from_millis(u64::from(ms))) {
            Ok(()) => DSTCALIB_OK,
            Err(_) => DSTCALIB_TERMINATE,
        })
    })
}

/// The scan publisher (`lidar/scan`) with at most one outstanding loan.
pub struct DstcalibScanPublisher {
    publisher: SlicePublisher<ScanHeader, PointXYZI>,
    loan: Option<Loan<ScanHeader, PointXYZI>>,
}

/// The image publisher (`camera/image`) with at most one outstanding loan.
pub struct DstcalibImagePublisher {
    publisher: SlicePublisher<ImageHeader, u8>,
    loan: Option<Loan<ImageHeader, u8>>,
}

/// Generates create / loan / send / destroy for one publisher kind.
macro_rules! publisher_api {
    ($ty:ident, $stream:expr, $H:ty, $T:ty, $cap:expr, $create:ident, $loan:ident, $send:ident, $destroy:ident, $what:literal) => {
        #[doc = concat!("Opens the ", $what, " publisher; `capacity` is the largest payload (elements) it will ever send (at most the schema's maximum).")]
        ///
        /// # Safety
        /// `node` is a live node; `out` points to writable storage.
        #[no_mangle]
        pub unsafe extern "C" fn $create(node: *const DstcalibNode, capacity: u32, out: *mut *mut $ty) -> c_int {
            guard(|| {
                out_arg(out, "out")?;
                // SAFETY: the caller's contract.
                let node = unsafe { node.as_ref() }.ok_or((DSTCALIB_E_ARG, "node is NULL".to_string()))?;
                let cap = capacity as usize;
                if cap == 0 || cap > $cap {
                    return Err((DSTCALIB_E_ARG, format!("capacity {cap} is outside 1..={}", $cap)));
                }
                let publisher = node.0.publisher::<$H, $T>($stream, cap).map_err(ipc_err)?;
                // SAFETY: `out` is non-NULL and writable.
                unsafe { *out = Box::into_raw(Box::new($ty { publisher, loan: None })) };
                Ok(DSTCALIB_OK)
            })
        }

        #[doc = concat!("Loans a ", $what, " sample of `len` elements in shared memory: `*header` and `*payload` point into it; fill both, then send. One loan at a time.")]
        ///
        /// # Safety
        /// `publisher` is live; `header` and `payload` point to writable storage. The
        /// pointers written stay valid until the next send or destroy.
        #[no_mangle]
        pub unsafe extern "C" fn $loan(
            publisher: *mut $ty,
            len: u32,
            header: *mut *mut $H,
            payload: *mut *mut $T,
        ) -> c_int {
            guard(|| {
                out_arg(header, "header")?;
                out_arg(payload, "payload")?;
                // SAFETY: the caller's contract.
                let p = unsafe { publisher.as_mut() }.ok_or((DSTCALIB_E_ARG, "publisher is NULL".to_string()))?;
                if p.loan.is_some() {
                    return Err((DSTCALIB_E_STATE, "a loan is outstanding: send it first".to_string()));
                }
                let mut loan = p.publisher.loan(len as usize).map_err(ipc_err)?;
                *loan.user_header_mut() = <$H>::default();
                let data: &mut [MaybeUninit<$T>] = loan.payload_mut();
                // SAFETY: both out-pointers are non-NULL; the sample lives in `p.loan`
                // (moving the handle does not move the shared memory it points to).
                unsafe {
                    *payload = data.as_mut_ptr().cast::<$T>();
                    *header = loan.user_header_mut() as *mut $H;
                }
                p.loan = Some(loan);
                Ok(DSTCALIB_OK)
            })
        }

        #[doc = concat!("Sends the loaned ", $what, " sample and wakes the pipeline. Returns the number of subscribers reached (>= 0) or an error code.")]
        ///
        /// # Safety
        /// `publisher` is live and every payload element of the loan was written.
        #[no_mangle]
        pub unsafe extern "C" fn $send(publisher: *mut $ty) -> c_int {
            guard(|| {
                // SAFETY: the caller's contract.
                let p = unsafe { publisher.as_mut() }.ok_or((DSTCALIB_E_ARG, "publisher is NULL".to_string()))?;
                let loan = p.loan.take().ok_or((DSTCALIB_E_STATE, "no loan to send: loan first".to_string()))?;
                // SAFETY: the caller wrote every element (contract above).
                let reached = unsafe { p.publisher.send(loan) }.map_err(ipc_err)?;
                Ok(reached.min(c_int::MAX as usize) as c_int)
            })
        }

        #[doc = concat!("Closes the ", $what, " publisher (NULL is ignored); an unsent loan is returned unsent.")]
        ///
        /// # Safety
        /// `publisher` came from the create call and is not used afterwards.
        #[no_mangle]
        pub unsafe extern "C" fn $destroy(publisher: *mut $ty) {
            if !publisher.is_null() {
                // SAFETY: a pointer from Box::into_raw, destroyed once.
                drop(unsafe { Box::from_raw(publisher) });
            }
        }
    };
}

publisher_api!(
    DstcalibScanPublisher,
    Stream::Scan,
    ScanHeader,
    PointXYZI,
    MAX_SCAN_POINTS,
    dstcalib_scan_publisher_create,
    dstcalib_scan_loan,
    dstcalib_scan_send,
    dstcalib_scan_publisher_destroy,
    "lidar/scan"
);
publisher_api!(
    DstcalibImagePublisher,
    Stream::Image,
    ImageHeader,
    u8,
    MAX_IMAGE_BYTES,
    dstcalib_image_publisher_create,
    dstcalib_image_loan,
    dstcalib_image_send,
    dstcalib_image_publisher_destroy,
    "camera/image"
);

/// The three calls of a fixed-size stream's subscriber (`calib/extrinsic`, `calib/paths`):
/// create, latest (`DSTCALIB_OK` with a value newer than the last call, `DSTCALIB_NO_DATA`
/// without one), destroy (NULL ignored). The latest value is delivered on connect.
macro_rules! value_subscriber_api {
    ($ty:ident, $value:ty, $stream:expr, $create:ident, $latest:ident, $destroy:ident, $what:literal) => {
        pub struct $ty(ValueSubscriber<$value>);

        #[doc = concat!("Subscribes to `", $what, "`.")]
        ///
        /// # Safety
        /// `node` is a live node; `out` points to writable storage.
        #[no_mangle]
        pub unsafe extern "C" fn $create(node: *const DstcalibNode, out: *mut *mut $ty) -> c_int {
            guard(|| {
                out_arg(out, "out")?;
                // SAFETY: the caller's contract.
                let node = unsafe { node.as_ref() }.ok_or((DSTCALIB_E_ARG, "node is NULL".to_string()))?;
                let sub = node.0.value_subscriber::<$value>($stream).map_err(ipc_err)?;
                // SAFETY: `out` is non-NULL and writable.
                unsafe { *out = Box::into_raw(Box::new($ty(sub))) };
                Ok(DSTCALIB_OK)
            })
        }

        #[doc = concat!("Copies the newest `", $what, "` value into `*out`. Check its `schema_version`.")]
        ///
        /// # Safety
        /// `sub` is live; `out` points to writable storage for one value.
        #[no_mangle]
        pub unsafe extern "C" fn $latest(sub: *const $ty, out: *mut $value) -> c_int {
            guard(|| {
                out_arg(out, "out")?;
                // SAFETY: the caller's contract.
                let sub = unsafe { sub.as_ref() }.ok_or((DSTCALIB_E_ARG, "subscriber is NULL".to_string()))?;
                match sub.0.latest().map_err(ipc_err)? {
                    Some(e) => {
                        // SAFETY: `out` is non-NULL and writable.
                        unsafe { out.write(e) };
                        Ok(DSTCALIB_OK)
                    }
                    None => Ok(DSTCALIB_NO_DATA),
                }
            })
        }

        /// Closes the subscriber (NULL is ignored).
        ///
        /// # Safety
        /// `sub` came from the create call and is not used afterwards.
        #[no_mangle]
        pub unsafe extern "C" fn $destroy(sub: *mut $ty) {
            if !sub.is_null() {
                // SAFETY: a pointer from Box::into_raw, destroyed once.
                drop(unsafe { Box::from_raw(sub) });
            }
        }
    };
}

// The estimate: check `state` (DSTCALIB_STATE_CONVERGED) before using it.
value_subscriber_api!(
    DstcalibExtrinsicSubscriber,
    Extrinsic,
    Stream::Extrinsic,
    dstcalib_extrinsic_subscriber_create,
    dstcalib_extrinsic_latest,
    dstcalib_extrinsic_subscriber_destroy,
    "calib/extrinsic"
);

// Each window's SB* and geometric estimates, their disagreement and which was published (only
// with a learned module in the pipeline): check `sb_star_valid` before using the SB* fields.
value_subscriber_api!(
    DstcalibPathsSubscriber,
    ipc_schemas::PathEstimates,
    Stream::Paths,
    dstcalib_paths_subscriber_create,
    dstcalib_paths_latest,
    dstcalib_paths_subscriber_destroy,
    "calib/paths"
);

/// The schema version this library speaks (compare with DSTCALIB_SCHEMA_VERSION of the
/// header you compiled against).
#[no_mangle]
pub extern "C" fn dstcalib_schema_version() -> u32 {
    ipc_schemas::SCHEMA_VERSION
}

#[cfg(test)]
mod tests {
    //! The contract a C caller relies on. Bugs caught: a NULL that crashes instead of
    //! returning DSTCALIB_E_ARG, a second loan that leaks or aliases the first, a send without
    //! a loan, a capacity the schema cannot carry, and an error without words.
    use super::*;
    use std::ptr::{null, null_mut};

    fn last_error() -> String {
        // SAFETY: the library's own NUL-terminated buffer, valid until the next call.
        unsafe { CStr::from_ptr(dstcalib_last_error()) }.to_string_lossy().into_owned()
    }

    #[test]
    fn nulls_bad_capacities_and_loan_misuse_are_refused_with_words() {
        let prefix = CString::new(format!("dstcalib_t_{}_capi_unit_", std::process::id())).unwrap();
        let rig = CString::new("unit").unwrap();
        let name = CString::new("c_side").unwrap();
        let mut node: *mut DstcalibNode = null_mut();
        unsafe {
            assert_eq!(dstcalib_node_create(null(), rig.as_ptr(), name.as_ptr(), &mut node), DSTCALIB_E_ARG);
            assert!(last_error().contains("prefix is NULL"), "{}", last_error());
            assert_eq!(dstcalib_node_create(prefix.as_ptr(), rig.as_ptr(), name.as_ptr(), &mut node), DSTCALIB_OK);
            let mut scans: *mut DstcalibScanPublisher = null_mut();
            assert_eq!(dstcalib_scan_publisher_create(node, 0, &mut scans), DSTCALIB_E_ARG);
            assert_eq!(dstcalib_scan_publisher_create(node, MAX_SCAN_POINTS as u32 + 1, &mut scans), DSTCALIB_E_ARG);
            assert!(last_error().contains("capacity"), "{}", last_error());
            assert_eq!(dstcalib_scan_publisher_create(node, 100, &mut scans), DSTCALIB_OK);
            assert_eq!(dstcalib_scan_send(scans), DSTCALIB_E_STATE);
            assert!(last_error().contains("no loan"), "{}", last_error());
            let (mut h, mut p): (*mut ScanHeader, *mut PointXYZI) = (null_mut(), null_mut());
            assert_eq!(dstcalib_scan_loan(scans, 101, &mut h, &mut p), DSTCALIB_E_IPC);
            assert!(last_error().contains("exceed"), "{}", last_error());
            assert_eq!(dstcalib_scan_loan(scans, 10, &mut h, &mut p), DSTCALIB_OK);
            assert!(!h.is_null() && !p.is_null());
            assert_eq!(dstcalib_scan_loan(scans, 10, &mut h, &mut p), DSTCALIB_E_STATE);
            for i in 0..10 {
                p.add(i).write(PointXYZI::new(i as f32, 0.0, 1.0, 0.5));
            }
            (*h).point_count = 10;
            assert_eq!(dstcalib_scan_send(scans), 0, "no subscriber yet: reaches 0");
            assert_eq!(dstcalib_scan_loan(null_mut(), 10, &mut h, &mut p), DSTCALIB_E_ARG);
            let mut sub: *mut DstcalibExtrinsicSubscriber = null_mut();
            assert_eq!(dstcalib_extrinsic_subscriber_create(node, &mut sub), DSTCALIB_OK);
            let mut e = Extrinsic::default();
            assert_eq!(dstcalib_extrinsic_latest(sub, &mut e), DSTCALIB_NO_DATA);
            assert_eq!(dstcalib_extrinsic_latest(sub, null_mut()), DSTCALIB_E_ARG);
            assert_eq!(dstcalib_wait_ms(node, 1), DSTCALIB_OK);
            dstcalib_extrinsic_subscriber_destroy(sub);
            dstcalib_scan_publisher_destroy(scans);
            dstcalib_node_destroy(node);
            dstcalib_node_destroy(null_mut());
        }
        assert_eq!(dstcalib_schema_version(), ipc_schemas::SCHEMA_VERSION);
        let _ = dstcalib_ipc::cleanup_prefix(prefix.to_str().unwrap());
    }
}
