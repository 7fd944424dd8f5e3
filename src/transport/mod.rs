//! The one transport trait of ARCHITECTURE.md: stage logic ([`crate::stages`]) never names a
//! transport; a driver ([`drive`]) takes messages from an [`Inbox`], hands the stage a view
//! of each, and sends what it makes to an [`Outbox`]. Here: threads joined by bounded
//! crossbeam channels (single process). The iceoryx2 transport is the `dstcalib_ipc` crate,
//! driven by the runtime's stage processes.

mod channel;

pub use channel::{channel, ChannelInbox, ChannelOutbox, Policy};

use crate::stages::{Reject, Stage};

/// Where a stage's messages come from.
pub trait Inbox {
    type Msg;
    /// Blocks until a message arrives; `None` once every sender is gone and the queue is
    /// empty (shutdown). A latest-wins inbox returns the newest message and counts the
    /// older ones it drops in [`Inbox::skipped`].
    fn recv(&mut self) -> Option<Self::Msg>;
    /// Messages dropped unseen so that the newest could be taken.
    fn skipped(&self) -> u64;
}

/// Where a stage's messages go.
pub trait Outbox<M> {
    /// Sends without ever waiting on a slow consumer when latest-wins (the oldest queued
    /// message is dropped instead and counted); a lossless outbox waits. `false` once the
    /// receiver is gone.
    fn send(&mut self, msg: M) -> bool;
    /// Messages dropped because the consumer was behind.
    fn dropped(&self) -> u64;
}

/// What a driven stage did, for `status` and the run summary.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct StageStats {
    pub name: String,
    /// Inputs taken.
    pub received: u64,
    /// Outputs sent.
    pub sent: u64,
    /// Inputs rejected as bad (each logged with its reason).
    pub rejected: u64,
    /// Inputs that were valid but unusable, or on which the stage failed.
    pub failed: u64,
    /// Inputs dropped unseen (latest wins) and outputs dropped at a full queue.
    pub skipped: u64,
    pub dropped: u64,
    /// Inputs that never reached the stage: overwritten in a full subscriber queue while the
    /// stage was busy (counted from gaps in `seq`; shared-memory transport only).
    pub lost: u64,
    /// The last reject reasons (at most 8), newest last.
    pub last_rejects: Vec<String>,
    /// Seconds spent inside `process`.
    pub busy_s: f64,
}

impl StageStats {
    /// Counts a rejected input by its kind (bad input, or unusable/failed), logs it, and keeps
    /// its reason among the last eight: what every driver does with a [`Reject`], threads and
    /// processes alike.
    pub fn count_reject(&mut self, e: &Reject) {
        match e {
            Reject::BadInput(_) => self.rejected += 1,
            Reject::Unusable(_) | Reject::Failed(_) => self.failed += 1,
        }
        tracing::warn!(stage = %self.name, "{e}");
        if self.last_rejects.len() == 8 {
            self.last_rejects.remove(0);
        }
        self.last_rejects.push(e.to_string());
    }
}

/// Runs `stage` until its inbox closes: each message is shown to the stage through `view`
/// (borrowing, so a shared-memory sample is read where it lies; mutable, so a stage that
/// keeps what it is given can take it out of an in-process message), and each output is combined
/// with its input message by `wrap` and sent on. Rejected inputs are counted and logged; the
/// stage goes on with the next. Returns when the inbox is closed or the outbox is gone.
pub fn drive<S, I, O, M>(
    stage: &mut S,
    inbox: &mut I,
    outbox: &mut O,
    view: impl for<'a> Fn(&'a mut I::Msg) -> S::In<'a>,
    wrap: impl FnMut(I::Msg, S::Out) -> M,
) -> StageStats
where
    S: Stage,
    I: Inbox,
    O: Outbox<M>,
{
    drive_then(stage, inbox, outbox, view, wrap, || {})
}

/// [`drive`], calling `after` once each message has been handled (processed, and its output
/// sent): how a lockstep replay learns that a frame is through.
pub fn drive_then<S, I, O, M>(
    stage: &mut S,
    inbox: &mut I,
    outbox: &mut O,
    view: impl for<'a> Fn(&'a mut I::Msg) -> S::In<'a>,
    mut wrap: impl FnMut(I::Msg, S::Out) -> M,
    mut after: impl FnMut(),
) -> StageStats
where
    S: Stage,
    I: Inbox,
    O: Outbox<M>,
{
    let mut stats = StageStats { name: stage.name().to_string(), ..Default::default() };
    while let Some(mut msg) = inbox.recv() {
        stats.received += 1;
        let t = std::time::Instant::now();
        let out = stage.process(view(&mut msg));
        stats.busy_s += t.elapsed().as_secs_f64();
        match out {
            Ok(Some(out)) => {
                if !outbox.send(wrap(msg, out)) {
                    break;
                }
                stats.sent += 1;
            }
            Ok(None) => {}
            Err(e) => stats.count_reject(&e),
        }
        after();
    }
    stats.skipped = inbox.skipped();
    stats.dropped = outbox.dropped();
    stats
}
