//! The one loop every stage process runs: sleep on a WaitSet until an input stream notifies
//! (or a source's tick, or a second passes), hand the stage the wake-up, beat. A stage's own
//! work — take the newest sample, pair by seq with what it holds back (`Pending`), process,
//! publish, count — is the closure it gives [`run_stage`]; the waiting, the signal handling
//! and the heartbeat are here once.

use super::Status;
use anyhow::{bail, Result};
use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use std::time::Duration;

/// What a wake-up tells the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    /// Wait for the next wake-up.
    Continue,
    /// The stage is done (a replay reached its end): stop cleanly.
    Stop,
}

/// What wakes a stage: its input streams' listeners, and a tick for a stage that paces itself
/// (the source).
#[derive(Default)]
pub struct Wakeups<'a> {
    pub listeners: Vec<&'a Listener<ipc::Service>>,
    pub tick: Option<Duration>,
}

impl<'a> Wakeups<'a> {
    /// Woken by these input streams.
    pub fn on(listeners: impl IntoIterator<Item = &'a Listener<ipc::Service>>) -> Self {
        Self { listeners: listeners.into_iter().collect(), tick: None }
    }

    /// Woken every `period` (a source that publishes at a rate).
    pub fn every(period: Duration) -> Self {
        Self { listeners: Vec::new(), tick: Some(period) }
    }
}

/// Runs a stage process until SIGINT/SIGTERM or until `on_wake` says [`Flow::Stop`]: after
/// every wake-up `on_wake` takes what arrived and does what is ready, then the status file is
/// written if a second has passed; a last beat on the way out.
pub(super) fn run_stage(
    status: &mut Status,
    wakeups: Wakeups<'_>,
    mut on_wake: impl FnMut(&mut Status) -> Result<Flow>,
) -> Result<()> {
    let ws =
        WaitSetBuilder::new().create::<ipc::Service>().map_err(|e| anyhow::anyhow!("creating the WaitSet: {e:?}"))?;
    let mut guards = Vec::new();
    for l in &wakeups.listeners {
        guards.push(ws.attach_notification(*l).map_err(|e| anyhow::anyhow!("attaching a listener: {e:?}"))?);
    }
    let _tick = match wakeups.tick {
        Some(t) => Some(ws.attach_interval(t).map_err(|e| anyhow::anyhow!("attaching the {t:?} tick: {e:?}"))?),
        None => None,
    };
    while wait(&ws)? {
        let flow = on_wake(status)?;
        status.beat(false);
        if flow == Flow::Stop {
            break;
        }
    }
    drop(guards);
    status.beat(true);
    Ok(())
}

/// Sleeps until an attachment fires or a second passes; false on SIGINT/SIGTERM.
///
/// iceoryx2 0.10 reports any EINTR of its reactor as `Interrupt` (documented as SIGINT), and
/// epoll_wait returns EINTR after a SIGSTOP/SIGCONT even without a handler: a stage that was
/// only paused (a debugger, a soak's SIGSTOP, a cgroup freeze) took it for Ctrl-C and exited.
/// A real SIGINT or SIGTERM is seen by the WaitSet's own check on the next call.
fn wait(ws: &WaitSet<ipc::Service>) -> Result<bool> {
    match ws.wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, Duration::from_secs(1)) {
        Ok(WaitSetRunResult::TerminationRequest) => Ok(false),
        Ok(WaitSetRunResult::Interrupt) => Ok(true),
        Ok(_) => Ok(true),
        Err(e) => bail!("WaitSet: {e:?}"),
    }
}
