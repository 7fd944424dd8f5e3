//! Bounded crossbeam channels as a transport (threads of one process).

use super::{Inbox, Outbox};
use crossbeam_channel::{Receiver, Sender, TrySendError};

/// What a full queue does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Policy {
    /// The sender waits (offline runs over a recording: every frame is used).
    Lossless,
    /// The oldest queued message is dropped and counted; the receiver takes the newest
    /// (live streams: nothing blocks the sensors).
    LatestWins,
}

/// A bounded channel of `capacity` messages with `policy`.
pub fn channel<M>(capacity: usize, policy: Policy) -> (ChannelOutbox<M>, ChannelInbox<M>) {
    let (tx, rx) = crossbeam_channel::bounded(capacity.max(1));
    let drop_side = (policy == Policy::LatestWins).then(|| rx.clone());
    (ChannelOutbox { tx, rx: drop_side, policy, dropped: 0 }, ChannelInbox { rx, policy, skipped: 0 })
}

pub struct ChannelOutbox<M> {
    tx: Sender<M>,
    /// For latest-wins: the sender drops the oldest queued message itself. (Lossless keeps
    /// no receiver, so a dead consumer disconnects the channel instead of blocking forever.)
    rx: Option<Receiver<M>>,
    policy: Policy,
    dropped: u64,
}

pub struct ChannelInbox<M> {
    rx: Receiver<M>,
    policy: Policy,
    skipped: u64,
}

impl<M> Outbox<M> for ChannelOutbox<M> {
    fn send(&mut self, msg: M) -> bool {
        match self.policy {
            Policy::Lossless => self.tx.send(msg).is_ok(),
            Policy::LatestWins => {
                let mut msg = msg;
                loop {
                    match self.tx.try_send(msg) {
                        Ok(()) => return true,
                        Err(TrySendError::Disconnected(_)) => return false,
                        Err(TrySendError::Full(m)) => {
                            msg = m;
                            if self.rx.as_ref().is_some_and(|rx| rx.try_recv().is_ok()) {
                                self.dropped += 1;
                            }
                        }
                    }
                }
            }
        }
    }

    fn dropped(&self) -> u64 {
        self.dropped
    }
}

impl<M> Inbox for ChannelInbox<M> {
    type Msg = M;

    fn recv(&mut self) -> Option<M> {
        let mut msg = self.rx.recv().ok()?;
        if self.policy == Policy::LatestWins {
            while let Ok(newer) = self.rx.try_recv() {
                msg = newer;
                self.skipped += 1;
            }
        }
        Some(msg)
    }

    fn skipped(&self) -> u64 {
        self.skipped
    }
}
