//! The iceoryx2 transport: slice services with a fixed-size user header (ipc_schemas), each
//! with a same-named event service so subscribers sleep on a WaitSet instead of polling.
//! Publishers loan a sample and write into it in place; subscribers read samples where they
//! lie. QoS comes from [`ipc_schemas::Stream::qos`], nowhere else.

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use ipc_schemas::Stream;
use std::fmt::Debug;
use std::mem::MaybeUninit;

mod admin;

use admin::restrict_global_segment;
pub use admin::{cleanup_prefix, files_of_prefix, nodes, remove_dead_nodes, services, NodeInfo};

/// iceoryx2's own error, kept as the source of an [`IpcError`] (its type is recoverable with
/// `downcast_ref`, e.g. `PublishSubscribeOpenOrCreateError`).
pub type Cause = Box<dyn std::error::Error + Send + Sync + 'static>;

/// Why the iceoryx2 side failed, one variant per operation, each with iceoryx2's error as its
/// source. `to_string()` names the operation; [`IpcError::chain`] adds the causes.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    /// The prefix, a node name or a service name is not a valid iceoryx2 name.
    #[error("{what} {name:?} is not a valid iceoryx2 name (letters, digits, _ and -)")]
    Name { what: &'static str, name: String, source: Cause },
    #[error("creating the iceoryx2 node {name:?}")]
    Node { name: String, source: Cause },
    /// A different schema version or dstcalib release on the other side gives
    /// `IncompatibleTypes` here.
    #[error("opening the {stream} service (a different schema version or dstcalib release on the other side gives IncompatibleTypes)")]
    OpenService { stream: &'static str, source: Cause },
    #[error("opening the event service of {stream}")]
    OpenEvent { stream: &'static str, source: Cause },
    /// Creating a publisher, subscriber, notifier or listener (`port`).
    #[error("creating the {stream} {port}")]
    CreatePort { stream: &'static str, port: &'static str, source: Cause },
    #[error("loaning a {stream} sample")]
    Loan { stream: &'static str, source: Cause },
    #[error("{stream}: a sample of {len} elements exceeds the service's capacity of {capacity}")]
    TooLarge { stream: &'static str, len: usize, capacity: usize },
    #[error("sending {stream}")]
    Send { stream: &'static str, source: Cause },
    #[error("notifying the subscribers of {stream}")]
    Notify { stream: &'static str, source: Cause },
    #[error("receiving {stream}")]
    Receive { stream: &'static str, source: Cause },
    /// Listing the pipeline's nodes or services (`what`).
    #[error("listing the {what}")]
    List { what: &'static str, source: Cause },
    /// A publish whose fill wrote fewer elements than it loaned: refused, nothing sent.
    #[error("{stream}: the sample was loaned for {len} elements but {written} were written; not sent")]
    ShortFill { stream: &'static str, written: usize, len: usize },
}

impl IpcError {
    /// The error with its causes, `operation: cause: ...` (for callers that print one string:
    /// the C ABI, log lines).
    pub fn chain(&self) -> String {
        let mut out = self.to_string();
        let mut cause = std::error::Error::source(self);
        while let Some(c) = cause {
            out.push_str(": ");
            out.push_str(&c.to_string());
            cause = c.source();
        }
        out
    }
}

/// iceoryx2's error as a [`Cause`].
pub(crate) fn cause(e: impl std::error::Error + Send + Sync + 'static) -> Cause {
    Box::new(e)
}

/// The iceoryx2 config of one pipeline: a prefix isolates a pipeline (and each test) from
/// every other user of shared memory on the machine. Never read from config files.
pub fn config(prefix: &str) -> Result<Config, IpcError> {
    let mut config = Config::default();
    config.global.prefix = FileName::new(prefix.as_bytes()).map_err(|e| IpcError::Name {
        what: "prefix",
        name: prefix.into(),
        source: cause(e),
    })?;
    Ok(config)
}

/// Applies a stream's QoS to a publish-subscribe service builder (slice and value services
/// alike): the one place the QoS meets iceoryx2.
fn with_qos<P, H>(
    b: iceoryx2::service::builder::publish_subscribe::Builder<P, H, ipc::Service>,
    q: &ipc_schemas::Qos,
) -> iceoryx2::service::builder::publish_subscribe::Builder<P, H, ipc::Service>
where
    P: Debug + IceoryxSend + ?Sized,
    H: Debug + ZeroCopySend,
{
    b.subscriber_max_buffer_size(q.buffer)
        .subscriber_max_borrowed_samples(q.max_borrowed)
        .history_size(q.history)
        .max_publishers(q.max_publishers)
        .max_subscribers(q.max_subscribers)
        .max_nodes(q.max_nodes)
        .enable_safe_overflow(q.safe_overflow)
}

/// A node of a pipeline: one per process (or per stage thread).
pub struct IpcNode {
    pub node: Node<ipc::Service>,
    pub rig: String,
}

impl IpcNode {
    /// A node that leaves SIGINT/SIGTERM to the caller (tests, threads, benchmarks).
    pub fn new(prefix: &str, name: &str, rig: &str) -> Result<Self, IpcError> {
        Self::with_signals(prefix, name, rig, SignalHandlingMode::Disabled)
    }

    /// A stage process's node: SIGINT/SIGTERM end `node.wait` and WaitSet waits, so the
    /// process stops cleanly between samples.
    pub fn for_process(prefix: &str, name: &str, rig: &str) -> Result<Self, IpcError> {
        Self::with_signals(prefix, name, rig, SignalHandlingMode::HandleTerminationRequests)
    }

    fn with_signals(prefix: &str, name: &str, rig: &str, mode: SignalHandlingMode) -> Result<Self, IpcError> {
        let config = config(prefix)?;
        let node = NodeBuilder::new()
            .name(&NodeName::new(name).map_err(|e| IpcError::Name {
                what: "node name",
                name: name.into(),
                source: cause(e),
            })?)
            .config(&config)
            .signal_handling_mode(mode)
            .create::<ipc::Service>()
            .map_err(|e| IpcError::Node { name: name.into(), source: cause(e) })?;
        restrict_global_segment(prefix);
        Ok(Self { node, rig: rig.to_string() })
    }

    fn service_name(&self, stream: Stream, suffix: &str) -> Result<ServiceName, IpcError> {
        let name = format!("{}{suffix}", ipc_schemas::service_name(&self.rig, stream));
        ServiceName::new(&name).map_err(|e| IpcError::Name {
            what: "service name",
            name: name.clone(),
            source: cause(e),
        })
    }

    fn notifier(&self, stream: Stream) -> Result<Notifier<ipc::Service>, IpcError> {
        self.event(stream)?.notifier_builder().create().map_err(|e| IpcError::CreatePort {
            stream: stream.name(),
            port: "notifier",
            source: cause(e),
        })
    }

    fn listener(&self, stream: Stream) -> Result<Listener<ipc::Service>, IpcError> {
        self.event(stream)?.listener_builder().create().map_err(|e| IpcError::CreatePort {
            stream: stream.name(),
            port: "listener",
            source: cause(e),
        })
    }

    fn event(
        &self,
        stream: Stream,
    ) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, IpcError> {
        self.node
            .service_builder(&self.service_name(stream, "/event")?)
            .event()
            .max_notifiers(4)
            .max_listeners(8)
            .max_nodes(16)
            .open_or_create()
            .map_err(|e| IpcError::OpenEvent { stream: stream.name(), source: cause(e) })
    }

    fn pubsub<H, T>(
        &self,
        stream: Stream,
        max_slice_len: usize,
    ) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [T], H>, IpcError>
    where
        H: Debug + ZeroCopySend + Default + Copy + 'static,
        T: Debug + ZeroCopySend + Copy + 'static,
    {
        let q = stream.qos(max_slice_len);
        with_qos(
            self.node.service_builder(&self.service_name(stream, "")?).publish_subscribe::<[T]>().user_header::<H>(),
            &q,
        )
        .open_or_create()
        .map_err(|e| IpcError::OpenService { stream: stream.name(), source: cause(e) })
    }

    /// A publisher of `stream` with payloads of up to `max_slice_len` elements.
    pub fn publisher<H, T>(&self, stream: Stream, max_slice_len: usize) -> Result<SlicePublisher<H, T>, IpcError>
    where
        H: Debug + ZeroCopySend + Default + Copy + 'static,
        T: Debug + ZeroCopySend + Copy + 'static,
    {
        let q = stream.qos(max_slice_len);
        let service = self.pubsub::<H, T>(stream, max_slice_len)?;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(max_slice_len.max(1))
            .allocation_strategy(AllocationStrategy::Static)
            .max_loaned_samples(q.max_loaned)
            .create()
            .map_err(|e| IpcError::CreatePort { stream: stream.name(), port: "publisher", source: cause(e) })?;
        let notifier = self.notifier(stream)?;
        Ok(SlicePublisher { publisher, notifier, stream, max_slice_len })
    }

    /// The publisher in `slot`, (re)created for payloads of `capacity` elements when there is
    /// none yet or the one there is too small (the first frame tells a stage its sizes).
    pub fn publisher_in<'s, H, T>(
        &self,
        slot: &'s mut Option<SlicePublisher<H, T>>,
        stream: Stream,
        capacity: usize,
    ) -> Result<&'s SlicePublisher<H, T>, IpcError>
    where
        H: Debug + ZeroCopySend + Default + Copy + 'static,
        T: Debug + ZeroCopySend + Copy + 'static,
    {
        if slot.as_ref().is_none_or(|p| p.max_slice_len < capacity) {
            *slot = Some(self.publisher(stream, capacity)?);
        }
        Ok(slot.as_ref().expect("set above"))
    }

    /// A subscriber of `stream`, with the listener to attach to a WaitSet.
    pub fn subscriber<H, T>(&self, stream: Stream, max_slice_len: usize) -> Result<SliceSubscriber<H, T>, IpcError>
    where
        H: Debug + ZeroCopySend + Default + Copy + 'static,
        T: Debug + ZeroCopySend + Copy + 'static,
    {
        let service = self.pubsub::<H, T>(stream, max_slice_len)?;
        let subscriber = service.subscriber_builder().create().map_err(|e| IpcError::CreatePort {
            stream: stream.name(),
            port: "subscriber",
            source: cause(e),
        })?;
        let listener = self.listener(stream)?;
        Ok(SliceSubscriber { subscriber, listener, stream })
    }
}

/// A loaned, not yet sent slice sample.
pub type Loan<H, T> = iceoryx2::sample_mut_uninit::SampleMutUninit<ipc::Service, [MaybeUninit<T>], H>;

pub struct SlicePublisher<H: Debug + ZeroCopySend + 'static, T: Debug + ZeroCopySend + 'static> {
    publisher: Publisher<ipc::Service, [T], H>,
    notifier: Notifier<ipc::Service>,
    pub stream: Stream,
    pub max_slice_len: usize,
}

impl<H, T> SlicePublisher<H, T>
where
    H: Debug + ZeroCopySend + Default + Copy + 'static,
    T: Debug + ZeroCopySend + Copy + 'static,
{
    /// Loans a sample of `len` elements, lets `fill` write the header and the payload in place
    /// through a [`SliceWriter`], sends it and wakes the subscribers. Returns the subscribers
    /// reached. A fill that writes fewer than `len` elements is refused
    /// ([`IpcError::ShortFill`]) and nothing is sent: no subscriber ever reads memory that was
    /// not written.
    pub fn publish(&self, len: usize, fill: impl FnOnce(&mut H, &mut SliceWriter<'_, T>)) -> Result<usize, IpcError> {
        let mut sample = self.loan(len)?;
        let mut header = H::default();
        let mut writer = SliceWriter { out: sample.payload_mut(), filled: 0 };
        fill(&mut header, &mut writer);
        let written = writer.filled;
        if written != len {
            // The loan goes back to the pool unsent when `sample` drops.
            return Err(IpcError::ShortFill { stream: self.stream.name(), written, len });
        }
        *sample.user_header_mut() = header;
        // SAFETY: the writer wrote elements 0..filled in order and filled == len, the payload's
        // length; T is Copy (no drop).
        unsafe { self.send(sample) }
    }

    /// Loans a sample of `len` elements for a caller that fills it across calls (the C ABI);
    /// [`SlicePublisher::send`] sends it.
    pub fn loan(&self, len: usize) -> Result<Loan<H, T>, IpcError> {
        if len > self.max_slice_len {
            return Err(IpcError::TooLarge { stream: self.stream.name(), len, capacity: self.max_slice_len });
        }
        self.publisher
            .loan_slice_uninit(len)
            .map_err(|e| IpcError::Loan { stream: self.stream.name(), source: cause(e) })
    }

    /// Sends a loan whose header and every element the caller has written, and wakes the
    /// subscribers.
    ///
    /// # Safety
    /// Every element of the payload must have been initialised.
    pub unsafe fn send(&self, sample: Loan<H, T>) -> Result<usize, IpcError> {
        // SAFETY: the caller's contract.
        let sample = unsafe { sample.assume_init() };
        let reached = sample.send().map_err(|e| IpcError::Send { stream: self.stream.name(), source: cause(e) })?;
        self.notifier.notify().map_err(|e| IpcError::Notify { stream: self.stream.name(), source: cause(e) })?;
        Ok(reached)
    }

    /// Publishes a copy of `data` (for small payloads and tests).
    pub fn publish_copy(&self, header: H, data: &[T]) -> Result<usize, IpcError> {
        self.publish(data.len(), |h, out| {
            *h = header;
            out.extend_from_slice(data);
        })
    }
}

/// Writes a loaned payload front to back and counts what it wrote: the only way
/// [`SlicePublisher::publish`] lets safe code fill shared memory, so that what is sent is
/// exactly what was written.
pub struct SliceWriter<'a, T> {
    out: &'a mut [MaybeUninit<T>],
    filled: usize,
}

impl<T: Copy> SliceWriter<'_, T> {
    /// Copies as much of `src` as fits after what is written (one memcpy, see
    /// [`write_slice`]); returns how many elements it copied.
    pub fn extend_from_slice(&mut self, src: &[T]) -> usize {
        let n = write_slice(&mut self.out[self.filled..], src);
        self.filled += n;
        n
    }

    /// Appends one element; false when the payload is full.
    pub fn push(&mut self, value: T) -> bool {
        match self.out.get_mut(self.filled) {
            Some(slot) => {
                slot.write(value);
                self.filled += 1;
                true
            }
            None => false,
        }
    }

    /// Elements written so far.
    pub fn written(&self) -> usize {
        self.filled
    }

    /// Elements still to write.
    pub fn remaining(&self) -> usize {
        self.out.len() - self.filled
    }
}

/// Copies `src` into the start of a loaned payload with one memcpy: large blocks are then
/// written with non-temporal stores (a per-element loop made the subscriber's wake-up 4x
/// slower at 8 MB, BENCHMARKS.md). Copies `min(out.len(), src.len())` elements and returns
/// that count.
pub fn write_slice<T: Copy>(out: &mut [MaybeUninit<T>], src: &[T]) -> usize {
    let n = out.len().min(src.len());
    // SAFETY: MaybeUninit<T> has the layout of T; both ranges hold at least n elements, and a
    // `&mut` loan cannot overlap a shared `&` slice.
    unsafe { std::ptr::copy_nonoverlapping(src.as_ptr(), out.as_mut_ptr().cast::<T>(), n) };
    n
}

pub struct SliceSubscriber<H: Debug + ZeroCopySend + 'static, T: Debug + ZeroCopySend + 'static> {
    subscriber: Subscriber<ipc::Service, [T], H>,
    pub listener: Listener<ipc::Service>,
    pub stream: Stream,
}

impl<H, T> SliceSubscriber<H, T>
where
    H: Debug + ZeroCopySend + Default + Copy + 'static,
    T: Debug + ZeroCopySend + Copy + 'static,
{
    /// The next queued sample, if any.
    pub fn receive(&self) -> Result<Option<Sample<ipc::Service, [T], H>>, IpcError> {
        self.subscriber.receive().map_err(|e| IpcError::Receive { stream: self.stream.name(), source: cause(e) })
    }

    /// Empties the listener's wake-ups (after a WaitSet woke on it).
    pub fn drain_events(&self) {
        let _ = self.listener.try_wait(|_| {});
    }
}

/// A fixed-size (non-slice) stream such as `calib/extrinsic`.
pub struct ValuePublisher<T: Debug + ZeroCopySend + 'static> {
    publisher: Publisher<ipc::Service, T, ()>,
    notifier: Notifier<ipc::Service>,
    pub stream: Stream,
}

pub struct ValueSubscriber<T: Debug + ZeroCopySend + 'static> {
    subscriber: Subscriber<ipc::Service, T, ()>,
    pub listener: Listener<ipc::Service>,
    pub stream: Stream,
}

impl IpcNode {
    fn value_service<T: Debug + ZeroCopySend + Copy + 'static>(
        &self,
        stream: Stream,
    ) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()>, IpcError> {
        let q = stream.qos(1);
        with_qos(self.node.service_builder(&self.service_name(stream, "")?).publish_subscribe::<T>(), &q)
            .open_or_create()
            .map_err(|e| IpcError::OpenService { stream: stream.name(), source: cause(e) })
    }

    pub fn value_publisher<T: Debug + ZeroCopySend + Copy + 'static>(
        &self,
        stream: Stream,
    ) -> Result<ValuePublisher<T>, IpcError> {
        let q = stream.qos(1);
        let publisher = self
            .value_service::<T>(stream)?
            .publisher_builder()
            .max_loaned_samples(q.max_loaned)
            .create()
            .map_err(|e| IpcError::CreatePort { stream: stream.name(), port: "publisher", source: cause(e) })?;
        let notifier = self.notifier(stream)?;
        Ok(ValuePublisher { publisher, notifier, stream })
    }

    pub fn value_subscriber<T: Debug + ZeroCopySend + Copy + 'static>(
        &self,
        stream: Stream,
    ) -> Result<ValueSubscriber<T>, IpcError> {
        let subscriber = self
            .value_service::<T>(stream)?
            .subscriber_builder()
            .create()
            .map_err(|e| IpcError::CreatePort { stream: stream.name(), port: "subscriber", source: cause(e) })?;
        let listener = self.listener(stream)?;
        Ok(ValueSubscriber { subscriber, listener, stream })
    }
}

impl<T: Debug + ZeroCopySend + Copy + 'static> ValuePublisher<T> {
    pub fn publish(&self, value: T) -> Result<usize, IpcError> {
        let sample = self
            .publisher
            .loan_uninit()
            .map_err(|e| IpcError::Loan { stream: self.stream.name(), source: cause(e) })?;
        let sample = sample.write_payload(value);
        let reached = sample.send().map_err(|e| IpcError::Send { stream: self.stream.name(), source: cause(e) })?;
        self.notifier.notify().map_err(|e| IpcError::Notify { stream: self.stream.name(), source: cause(e) })?;
        Ok(reached)
    }
}

impl<T: Debug + ZeroCopySend + Copy + 'static> ValueSubscriber<T> {
    /// The newest queued value, if any (older ones are dropped: the newest estimate wins).
    pub fn latest(&self) -> Result<Option<T>, IpcError> {
        let _ = self.listener.try_wait(|_| {});
        let mut latest = None;
        while let Some(s) =
            self.subscriber.receive().map_err(|e| IpcError::Receive { stream: self.stream.name(), source: cause(e) })?
        {
            latest = Some(*s.payload());
        }
        Ok(latest)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_schemas::ScanHeader;

    /// `publish` is safe code over shared memory: a fill that writes less than it loaned must
    /// be refused and send nothing (before, the unwritten tail went out as "initialised"
    /// memory), and a full fill arrives whole.
    #[test]
    fn a_short_fill_is_refused_and_a_full_one_arrives_whole() {
        let prefix = format!("dstcalib_ut_shortfill_{}_", std::process::id());
        {
            let node = IpcNode::new(&prefix, "shortfill", "ut").unwrap();
            let publisher = node.publisher::<ScanHeader, f32>(Stream::RelativeDepth, 8).unwrap();
            let subscriber = node.subscriber::<ScanHeader, f32>(Stream::RelativeDepth, 8).unwrap();
            let e = publisher.publish(8, |_, out| {
                out.extend_from_slice(&[1.0, 2.0, 3.0]);
            });
            match e {
                Err(IpcError::ShortFill { written: 3, len: 8, .. }) => {}
                other => panic!("expected a short-fill error, got {other:?}"),
            }
            // Too large for the service: refused before anything is loaned.
            match publisher.publish(9, |_, _| {}) {
                Err(IpcError::TooLarge { len: 9, capacity: 8, .. }) => {}
                other => panic!("expected a too-large error, got {other:?}"),
            }
            assert!(subscriber.receive().unwrap().is_none(), "a refused sample was sent");
            publisher
                .publish(4, |h, out| {
                    h.seq = 7;
                    assert_eq!(out.extend_from_slice(&[1.0, 2.0]), 2);
                    assert!(out.push(3.0) && out.push(4.0));
                    assert!(!out.push(5.0), "wrote past the loan");
                    assert_eq!((out.written(), out.remaining()), (4, 0));
                })
                .unwrap();
            let s = subscriber.receive().unwrap().expect("the full sample");
            assert_eq!((s.user_header().seq, s.payload()), (7, &[1.0f32, 2.0, 3.0, 4.0][..]));
        }
        cleanup_prefix(&prefix).unwrap();
        assert!(files_of_prefix(&prefix).is_empty(), "the test left shared memory behind");
    }

    /// iceoryx2's error stays the typed source of ours (a caller can downcast it), and the
    /// chain a C caller or a log line gets names both the operation and iceoryx2's cause.
    #[test]
    fn an_iceoryx2_error_is_kept_as_the_typed_source() {
        let e = IpcNode::new("bad prefix/", "n", "ut").err().expect("a prefix with a slash is refused");
        let source = std::error::Error::source(&e).expect("iceoryx2's error as the source");
        assert!(source.downcast_ref::<iceoryx2::prelude::SemanticStringError>().is_some(), "{source:?}");
        let chain = e.chain();
        assert!(
            chain.starts_with("prefix \"bad prefix/\" is not a valid iceoryx2 name")
                && chain.len() > e.to_string().len(),
            "{chain}"
        );
    }
}
