//! The streams of the pipeline and their quality of service, defined once.

/// The pipeline's services (`dstcalib/<rig>/<stream>`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Stream {
    /// `lidar/scan`: [`crate::ScanHeader`] + `[PointXYZI]`.
    Scan,
    /// `camera/image`: [`crate::ImageHeader`] + `[u8]`.
    Image,
    /// `sim/depth`: the synthetic world's exact depth ([`crate::DepthHeader`] + `[f32]`), only
    /// for the simulated monocular depth.
    TruthDepth,
    /// `depth/relative`: [`crate::DepthHeader`] + `[f32]` d^C.
    RelativeDepth,
    /// `depth/metric`: [`crate::DepthHeader`] + `[f32]` metres.
    MetricDepth,
    /// `depth/cloud`: [`crate::CloudHeader`] + `[PointXYZI]` (camera depth cloud Q).
    Cloud,
    /// `calib/extrinsic`: [`crate::Extrinsic`].
    Extrinsic,
    /// `learned/frame`: [`crate::LearnedHeader`] + an empty payload (with a module loaded).
    Learned,
    /// `calib/paths`: [`crate::PathEstimates`] (with a module loaded).
    Paths,
}

pub const STREAMS: [Stream; 9] = [
    Stream::Scan,
    Stream::Image,
    Stream::TruthDepth,
    Stream::RelativeDepth,
    Stream::MetricDepth,
    Stream::Cloud,
    Stream::Extrinsic,
    Stream::Learned,
    Stream::Paths,
];

/// A stream's QoS. Every sample a publisher may ever need is preallocated in shared memory:
/// `max_subscribers * (buffer + max_borrowed) + history + max_loaned` samples of
/// `max_slice_len` elements each ([`Qos::shared_memory_bytes`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    /// Samples queued per subscriber; with safe overflow the oldest is replaced when full.
    pub buffer: usize,
    /// Samples a subscriber may hold at once (pending pairs waiting for a slower stream).
    pub max_borrowed: usize,
    pub history: usize,
    /// More than one so a restarted publisher can attach while its dead predecessor is
    /// being cleaned up.
    pub max_publishers: usize,
    pub max_subscribers: usize,
    pub max_nodes: usize,
    pub safe_overflow: bool,
    pub max_loaned: usize,
    /// Largest payload slice, in elements.
    pub max_slice_len: usize,
}

/// Frames a stage may hold back while it waits for the matching sample of a slower stream
/// (the depth of frame N arrives a few LiDAR periods after its scan).
pub const PENDING_FRAMES: usize = 8;

impl Stream {
    pub fn name(self) -> &'static str {
        match self {
            Stream::Scan => "lidar/scan",
            Stream::Image => "camera/image",
            Stream::TruthDepth => "sim/depth",
            Stream::RelativeDepth => "depth/relative",
            Stream::MetricDepth => "depth/metric",
            Stream::Cloud => "depth/cloud",
            Stream::Extrinsic => "calib/extrinsic",
            Stream::Learned => "learned/frame",
            Stream::Paths => "calib/paths",
        }
    }

    /// The QoS of this stream, for payloads of at most `max_slice_len` elements (the
    /// deploy file's sensor sizes; see [`crate::MAX_SCAN_POINTS`] and friends for the limits).
    pub fn qos(self, max_slice_len: usize) -> Qos {
        let frames = Qos {
            buffer: PENDING_FRAMES,
            max_borrowed: PENDING_FRAMES + 1,
            history: 0,
            max_publishers: 2,
            max_subscribers: 4,
            max_nodes: 12,
            safe_overflow: true,
            max_loaned: 2,
            max_slice_len,
        };
        match self {
            // The estimate: a late subscriber gets the current one at once.
            Stream::Extrinsic | Stream::Paths => {
                Qos { buffer: 2, max_borrowed: 2, history: 1, max_subscribers: 8, max_slice_len: 1, ..frames }
            }
            // Payload-free samples (the header is the message).
            Stream::Learned => Qos { max_slice_len: 1, ..frames },
            _ => frames,
        }
    }
}

impl Qos {
    /// Shared memory one publisher of this stream preallocates, for elements of `elem_bytes`.
    pub fn shared_memory_bytes(&self, elem_bytes: usize) -> usize {
        let samples = self.max_subscribers * (self.buffer + self.max_borrowed) + self.history + self.max_loaned;
        samples * (self.max_slice_len * elem_bytes + 256)
    }
}
