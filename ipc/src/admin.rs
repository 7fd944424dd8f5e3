//! The administration of a pipeline's shared memory: cleanup of what dead nodes and stopped
//! pipelines left, the node and service listings (`dstcalib status`, the supervisor), and the
//! permissions of the prefix's global segment.

use crate::{cause, config, IpcError};
use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;

/// Removes what a pipeline with `prefix` left in shared memory and in iceoryx2's root
/// directory: first the resources of dead nodes (iceoryx2's own cleanup), then, if no node
/// of the prefix is alive any more, the prefix's remaining files (the global management
/// segment stays behind otherwise). Returns the files removed.
pub fn cleanup_prefix(prefix: &str) -> Result<usize, IpcError> {
    let config = config(prefix)?;
    let mut alive = 0;
    Node::<ipc::Service>::list(&config, |state| {
        match state {
            NodeState::Dead(view) => {
                let _ = view.try_remove_stale_resources();
            }
            NodeState::Alive(_) => alive += 1,
            _ => {}
        }
        CallbackProgression::Continue
    })
    .map_err(|e| IpcError::List { what: "nodes", source: cause(e) })?;
    if alive > 0 {
        return Ok(0);
    }
    let mut removed = 0;
    for f in files_of_prefix(prefix) {
        removed += usize::from(std::fs::remove_file(f).is_ok());
    }
    Ok(removed)
}

/// iceoryx2 0.10 creates the prefix's global management segment (a node counter) readable and
/// writable by every user (`enable_global_access`), whatever its `dev_permissions` feature; all
/// its other segments are owner-only. A pipeline runs as one user, so the owner takes the other
/// users' bits away (an open segment keeps working: only the mode changes). Best effort: a
/// segment another user created is left as it is.
pub(crate) fn restrict_global_segment(prefix: &str) {
    use std::os::unix::fs::PermissionsExt;
    let Ok(entries) = std::fs::read_dir("/dev/shm") else { return };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().to_string();
        if !(name.starts_with(prefix) && name.ends_with(".global_mgmt")) {
            continue;
        }
        if let Ok(m) = e.metadata() {
            let mode = m.permissions().mode();
            if mode & 0o077 != 0 {
                let _ = std::fs::set_permissions(e.path(), std::fs::Permissions::from_mode(mode & 0o700));
            }
        }
    }
}

/// The files a pipeline with `prefix` has in /dev/shm and in iceoryx2's root directory (empty
/// once it has stopped cleanly and [`cleanup_prefix`] ran).
pub fn files_of_prefix(prefix: &str) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for dir in ["/dev/shm", "/tmp/iceoryx2", "/tmp/iceoryx2/nodes", "/tmp/iceoryx2/services"] {
        let Ok(entries) = std::fs::read_dir(dir) else { continue };
        for e in entries.flatten() {
            if e.file_name().to_string_lossy().starts_with(prefix) && e.path().is_file() {
                out.push(e.path());
            }
        }
    }
    out
}

/// A node of a pipeline as iceoryx2 sees it (`dstcalib status`, the supervisor).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct NodeInfo {
    pub name: String,
    pub pid: Option<i32>,
    pub alive: bool,
}

fn list_nodes(prefix: &str, remove_dead: bool) -> Result<Vec<NodeInfo>, IpcError> {
    let config = config(prefix)?;
    let mut out = Vec::new();
    Node::<ipc::Service>::list(&config, |state| {
        let (view_details, alive) = match &state {
            NodeState::Alive(v) => (v.details().clone(), true),
            NodeState::Dead(v) => (v.details().clone(), false),
            _ => return CallbackProgression::Continue,
        };
        let info = NodeInfo {
            name: view_details.as_ref().map_or_else(|| "?".into(), |d| d.name().as_str().to_string()),
            pid: view_details.as_ref().map(|d| d.process_id().value()),
            alive,
        };
        if let (NodeState::Dead(v), true) = (state, remove_dead) {
            if let Err(e) = v.try_remove_stale_resources() {
                tracing::warn!("removing the shared memory of dead node {}: {e:?}", info.name);
            }
        }
        out.push(info);
        CallbackProgression::Continue
    })
    .map_err(|e| IpcError::List { what: "nodes", source: cause(e) })?;
    Ok(out)
}

/// The nodes of a pipeline, alive and dead.
pub fn nodes(prefix: &str) -> Result<Vec<NodeInfo>, IpcError> {
    list_nodes(prefix, false)
}

/// Removes the shared memory of every dead node of `prefix` (a process killed without
/// cleaning up) and returns those nodes; the live ones are left alone.
pub fn remove_dead_nodes(prefix: &str) -> Result<Vec<NodeInfo>, IpcError> {
    Ok(list_nodes(prefix, true)?.into_iter().filter(|n| !n.alive).collect())
}

/// The services of a pipeline (names as iceoryx2 holds them).
pub fn services(prefix: &str) -> Result<Vec<String>, IpcError> {
    let config = config(prefix)?;
    let mut out = Vec::new();
    ipc::Service::list(&config, |d| {
        out.push(d.static_details.name().as_str().to_string());
        CallbackProgression::Continue
    })
    .map_err(|e| IpcError::List { what: "services", source: cause(e) })?;
    out.sort();
    Ok(out)
}
