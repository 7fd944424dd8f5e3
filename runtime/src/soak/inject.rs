//! How the soak's faults are made: the read-only folder, the helper process that holds shared
//! memory until it is killed (`dstcalib soak-inject`), the malformed bursts and their accounting.

use crate::stage_name::StageName;
use crate::supervisor::Supervisor;
use anyhow::{bail, Context, Result};
use clap::Args;
use dstcalib_ipc::IpcNode;
use ipc_schemas::{ImageHeader, PointXYZI, ScanHeader, Stream, MAX_SCAN_POINTS, SCHEMA_VERSION};
use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Makes `dir` read-only (true) or writable again (false); Err if this machine can't.
pub(super) fn set_read_only(dir: &Path, on: bool) -> Result<()> {
    use std::os::unix::fs::PermissionsExt;
    let chmod = || std::fs::set_permissions(dir, std::fs::Permissions::from_mode(if on { 0o555 } else { 0o755 }));
    if !crate::sys::is_root() {
        return Ok(chmod()?);
    }
    // An immutable folder cannot be chmod-ed: the mode first when setting, last when clearing.
    if on {
        chmod()?;
    }
    crate::sys::set_immutable(dir, on).context("setting or clearing the folder's immutable flag (FS_IOC_SETFLAGS)")?;
    if !on {
        chmod()?;
    }
    Ok(())
}

/// Undoes a read-only fault however the soak ends.
pub(super) struct Writable(pub(super) Option<PathBuf>);
impl Drop for Writable {
    fn drop(&mut self) {
        if let Some(d) = self.0.take() {
            if let Err(e) = set_read_only(&d, false) {
                eprintln!("could not make {} writable again ({e:#}): run `chattr -i {}`", d.display(), d.display());
            }
        }
    }
}

/// A helper process (`dstcalib soak-inject`) that holds shared memory until it is killed.
pub(super) fn spawn_injector(sup: &Supervisor, what: &str) -> Result<Child> {
    let mut child = Command::new(std::env::current_exe()?)
        .args(["soak-inject", "--what", what, "--prefix", &sup.prefix, "--rig", &sup.deploy.pipeline.rig])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()?;
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().context("injector stdout")?).read_line(&mut line)?;
    if line.trim() != "ready" {
        let _ = child.kill();
        let _ = child.wait();
        bail!("the {what} injector did not get ready: {line:?}");
    }
    Ok(child)
}

/// Publishes 10 bad scans and 10 bad images, 20 ms apart; returns how many of each.
pub(super) fn send_malformed(sup: &Supervisor) -> Result<(u64, u64)> {
    let node = IpcNode::new(&sup.prefix, "soak-malformed", &sup.deploy.pipeline.rig)?;
    let scans = node.publisher::<ScanHeader, PointXYZI>(Stream::Scan, 1000)?;
    let images = node.publisher::<ImageHeader, u8>(Stream::Image, 3 * 64 * 32)?;
    // Let the subscribers connect to the new publishers.
    std::thread::sleep(Duration::from_millis(300));
    let pts: Vec<PointXYZI> = (0..1000).map(|i| PointXYZI::new(5.0 + i as f32 * 0.01, 0.0, 0.0, 0.5)).collect();
    let scan = |k: u64| ScanHeader {
        schema_version: SCHEMA_VERSION,
        seq: 1_000_000 + k,
        point_count: 1000,
        ..Default::default()
    };
    let good_image = ImageHeader { seq: 1_000_000, ..ImageHeader::rgb8(64, 32, 60.0, 60.0, 32.0, 16.0) };
    let px = vec![128u8; 3 * 64 * 32];
    let (mut n_scan, mut n_image) = (0, 0);
    for k in 0..10u64 {
        match k % 3 {
            0 => scans.publish_copy(ScanHeader { schema_version: 99, ..scan(k) }, &pts)?,
            1 => scans.publish_copy(ScanHeader { point_count: (MAX_SCAN_POINTS + 1) as u32, ..scan(k) }, &pts)?,
            _ => scans.publish_copy(scan(k), &pts[..500])?,
        };
        n_scan += 1;
        std::thread::sleep(Duration::from_millis(20));
        let img = match k % 4 {
            0 => ImageHeader { schema_version: 7, ..good_image },
            1 => ImageHeader { width: 0, ..good_image },
            2 => ImageHeader { fx: f64::NAN, ..good_image },
            _ => ImageHeader { height: 31, ..good_image },
        };
        images.publish_copy(img, &px)?;
        n_image += 1;
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok((n_scan, n_image))
}

pub(super) fn header_rejects(v: &serde_json::Value, stream: Stream) -> u64 {
    v["header_rejects"][stream.name()].as_u64().unwrap_or(0)
}

/// Which stages subscribe to a sensor stream.
pub(super) fn subscribers(stream: Stream) -> &'static [StageName] {
    match stream {
        Stream::Scan => &[StageName::Refine, StageName::Average],
        Stream::Image => &[StageName::Depth, StageName::Average],
        _ => &[],
    }
}

#[derive(Debug, Args)]
pub struct InjectArgs {
    /// `loan`: a publisher holding a loaned sample; `hold`: a subscriber holding samples.
    #[arg(long)]
    pub what: String,
    /// The pipeline's iceoryx2 prefix.
    #[arg(long)]
    pub prefix: String,
    /// The pipeline's rig (service names dstcalib/<rig>/<stream>).
    #[arg(long)]
    pub rig: String,
}

/// `dstcalib soak-inject`: holds shared memory of a pipeline until killed (prints `ready`).
pub fn inject_process(a: &InjectArgs) -> Result<()> {
    use std::io::Write;
    let node = IpcNode::new(&a.prefix, "soak-inject", &a.rig)?;
    match a.what.as_str() {
        "loan" => {
            let p = node.publisher::<ScanHeader, PointXYZI>(Stream::Scan, 1000)?;
            let loan = p.loan(1000)?;
            println!("ready");
            std::io::stdout().flush()?;
            loop {
                std::thread::sleep(Duration::from_secs(1));
                let _ = &loan;
            }
        }
        "hold" => {
            let sub = node.subscriber::<ScanHeader, PointXYZI>(Stream::Scan, 0)?;
            let mut held = Vec::new();
            let t0 = Instant::now();
            while held.len() < 4 && t0.elapsed() < Duration::from_secs(30) {
                while let Some(s) = sub.receive()? {
                    held.push(s);
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            println!("ready");
            std::io::stdout().flush()?;
            loop {
                std::thread::sleep(Duration::from_secs(1));
                let _ = &held;
            }
        }
        other => bail!("--what {other}: expected loan or hold"),
    }
}
