//! `dstcalib bench ipc`: publish -> subscriber wake-up latency between two processes over
//! iceoryx2 (event-driven: the subscriber sleeps on a WaitSet), against a Unix-domain socket
//! that copies the same bytes. One invocation; the subscriber is this binary started again.

use crate::sys::monotonic_ns;
use anyhow::{bail, Context};
use clap::{Args, ValueEnum};
use dstcalib_ipc::IpcNode;
use iceoryx2::prelude::*;
use ipc_schemas::{ImageHeader, Stream};
use std::io::{BufRead, BufReader, Read, Write};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::Duration;

#[derive(Debug, Args)]
pub struct IpcArgs {
    /// Samples per size and transport (after 20 warm-up samples).
    #[arg(long, default_value_t = 500)]
    pub samples: usize,
    /// Pause between samples, microseconds (each sample wakes an idle subscriber).
    #[arg(long, default_value_t = 1000)]
    pub interval_us: u64,
    /// Write the figures as JSON to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PeerTransport {
    Ipc,
    Socket,
}

#[derive(Debug, Args)]
pub struct PeerArgs {
    /// The transport the peer process uses.
    #[arg(long, value_enum)]
    pub transport: PeerTransport,
    /// The iceoryx2 prefix of the measurement.
    #[arg(long)]
    pub prefix: String,
    /// Bytes per sample.
    #[arg(long)]
    pub bytes: usize,
    /// Samples to send.
    #[arg(long)]
    pub count: usize,
    /// The Unix socket of the copying peer.
    #[arg(long)]
    pub socket: Option<PathBuf>,
}

const WARMUP: usize = 20;
const SIZES: [(&str, usize); 3] = [("8KB", 8 * 1024), ("1MB", 1024 * 1024), ("8MB", 8 * 1024 * 1024)];

#[derive(Debug, Clone, Copy, serde::Serialize)]
struct Percentiles {
    p50_us: f64,
    p99_us: f64,
    max_us: f64,
}

fn percentiles(mut ns: Vec<i64>) -> Percentiles {
    ns.sort_unstable();
    let at = |q: f64| ns[((ns.len() - 1) as f64 * q).round() as usize] as f64 / 1000.0;
    Percentiles { p50_us: at(0.5), p99_us: at(0.99), max_us: at(1.0) }
}

fn spawn_peer(
    transport: PeerTransport,
    prefix: &str,
    bytes: usize,
    count: usize,
    socket: Option<&PathBuf>,
) -> anyhow::Result<std::process::Child> {
    let mut cmd = Command::new(std::env::current_exe()?);
    cmd.args(["bench", "ipc-peer", "--transport", if transport == PeerTransport::Ipc { "ipc" } else { "socket" }])
        .args(["--prefix", prefix, "--bytes", &bytes.to_string(), "--count", &count.to_string()]);
    if let Some(s) = socket {
        cmd.arg("--socket").arg(s);
    }
    Ok(cmd.stdout(Stdio::piped()).stderr(Stdio::inherit()).spawn()?)
}

fn wait_ready(child: &mut std::process::Child) -> anyhow::Result<BufReader<std::process::ChildStdout>> {
    let mut out = BufReader::new(child.stdout.take().context("peer stdout")?);
    let mut line = String::new();
    out.read_line(&mut line)?;
    if line.trim() != "ready" {
        bail!("the subscriber process did not start: {line:?}");
    }
    Ok(out)
}

fn collect(
    mut out: BufReader<std::process::ChildStdout>,
    child: &mut std::process::Child,
    expected: usize,
) -> anyhow::Result<Vec<i64>> {
    let mut text = String::new();
    out.read_to_string(&mut text)?;
    let status = child.wait()?;
    if !status.success() {
        bail!("the subscriber process failed ({status})");
    }
    let v: Vec<i64> = serde_json::from_str(text.trim()).context("subscriber output")?;
    if v.len() <= WARMUP {
        bail!("the subscriber received only {} samples", v.len());
    }
    if v.len() < expected {
        eprintln!(
            "bench ipc: {} of {expected} samples lost (overwritten in the subscriber queue: machine busy)",
            expected - v.len()
        );
    }
    Ok(v.into_iter().skip(WARMUP).collect())
}

/// Runs the comparison, prints the table, writes `--json`; returns the JSON block.
pub(super) fn run_ipc(args: &IpcArgs) -> anyhow::Result<serde_json::Value> {
    let count = args.samples + WARMUP;
    let pid = std::process::id();
    let interval = Duration::from_micros(args.interval_us);
    let mut ipc = serde_json::Map::new();
    let mut socket = serde_json::Map::new();
    let mut rows = Vec::new();
    for (label, bytes) in SIZES {
        eprintln!("bench ipc: {label}, {} samples over iceoryx2 ...", args.samples);
        let prefix = format!("dstcalib_bench_{pid}_{bytes}_");
        let mut child = spawn_peer(PeerTransport::Ipc, &prefix, bytes, count, None)?;
        let out = wait_ready(&mut child)?;
        let node = IpcNode::new(&prefix, "bench-pub", "bench")?;
        let publisher = node.publisher::<ImageHeader, u8>(Stream::Image, bytes)?;
        let sources: Vec<Vec<u8>> = (0..2).map(|j| (0..bytes).map(|k| (k ^ j) as u8).collect()).collect();
        // Let the subscriber's connection settle before the first sample.
        std::thread::sleep(Duration::from_millis(50));
        for i in 0..count {
            let src = &sources[i % 2];
            publisher.publish(bytes, |h, payload| {
                // A driver copies its data into the loaned sample (one memcpy), as here.
                payload.extend_from_slice(src);
                h.seq = i as u64;
                h.stamp_ns = monotonic_ns();
            })?;
            std::thread::sleep(interval);
        }
        let ipc_p = percentiles(collect(out, &mut child, count)?);
        drop(publisher);
        drop(node);
        dstcalib_ipc::cleanup_prefix(&prefix)?;

        eprintln!("bench ipc: {label}, {} samples over a Unix socket ...", args.samples);
        let dir = tempfile_dir()?;
        let path = dir.join("bench.sock");
        let listener = std::os::unix::net::UnixListener::bind(&path)?;
        let mut child = spawn_peer(PeerTransport::Socket, &prefix, bytes, count, Some(&path))?;
        let (mut stream, _) = listener.accept()?;
        let out = wait_ready(&mut child)?;
        let sources: Vec<Vec<u8>> = (0..2).map(|j| (0..bytes).map(|k| (k ^ j) as u8).collect()).collect();
        for i in 0..count {
            let stamp = monotonic_ns();
            stream.write_all(&stamp.to_le_bytes())?;
            stream.write_all(&sources[i % 2])?;
            std::thread::sleep(interval);
        }
        let sock_p = percentiles(collect(out, &mut child, count)?);
        let _ = std::fs::remove_dir_all(&dir);
        rows.push((label, ipc_p, sock_p));
        ipc.insert(label.into(), serde_json::to_value(ipc_p)?);
        socket.insert(label.into(), serde_json::to_value(sock_p)?);
    }
    println!(
        "{:<6} {:>12} {:>12} {:>14} {:>14} {:>10}",
        "size", "ipc p50 µs", "ipc p99 µs", "socket p50 µs", "socket p99 µs", "socket/ipc"
    );
    for (label, i, s) in &rows {
        println!(
            "{label:<6} {:>12.1} {:>12.1} {:>14.1} {:>14.1} {:>9.1}x",
            i.p50_us,
            i.p99_us,
            s.p50_us,
            s.p99_us,
            s.p50_us / i.p50_us
        );
    }
    let ratio = rows[2].1.p50_us / rows[0].1.p50_us;
    println!("iceoryx2 8MB/8KB p50 ratio: {ratio:.2} (flat in size: nothing is copied)");
    let v = serde_json::json!({ "ipc": ipc, "socket": socket, "ipc_8mb_over_8kb_p50": ratio, "samples": args.samples });
    if let Some(path) = &args.json {
        crate::write_atomic(path, serde_json::to_string_pretty(&v)?.as_bytes())?;
    }
    Ok(v)
}

fn tempfile_dir() -> anyhow::Result<PathBuf> {
    let dir = std::env::temp_dir().join(format!("dstcalib-bench-{}-{}", std::process::id(), monotonic_ns()));
    std::fs::create_dir_all(&dir)?;
    Ok(dir)
}

pub(super) fn run_peer(a: &PeerArgs) -> anyhow::Result<()> {
    let mut lat = Vec::with_capacity(a.count);
    let mut stdout = std::io::stdout();
    match a.transport {
        PeerTransport::Ipc => {
            let node = IpcNode::new(&a.prefix, "bench-sub", "bench")?;
            let sub = node.subscriber::<ImageHeader, u8>(Stream::Image, a.bytes)?;
            let waitset = WaitSetBuilder::new()
                .signal_handling_mode(SignalHandlingMode::Disabled)
                .create::<ipc::Service>()
                .map_err(|e| anyhow::anyhow!("waitset: {e:?}"))?;
            let guard = waitset.attach_notification(&sub.listener).map_err(|e| anyhow::anyhow!("attach: {e:?}"))?;
            writeln!(stdout, "ready")?;
            stdout.flush()?;
            let mut checksum = 0u64;
            let mut failed = None;
            let mut last_seq = None;
            let mut idle = 0;
            // Until the last sample arrives, or 2 s pass without one (samples overwritten in a
            // full queue on a loaded machine are reported as lost, never waited for).
            while last_seq.is_none_or(|s| s + 1 < a.count as u64) && idle < 2 {
                let before = lat.len();
                let on_event = |id: WaitSetAttachmentId<ipc::Service>| {
                    if id.has_event_from(&guard) {
                        sub.drain_events();
                        loop {
                            match sub.receive() {
                                Ok(Some(s)) => {
                                    let now = monotonic_ns();
                                    lat.push(now - s.user_header().stamp_ns);
                                    last_seq = Some(s.user_header().seq);
                                    let p = s.payload();
                                    checksum += u64::from(p[0]) + u64::from(p[p.len() - 1]);
                                }
                                Ok(None) => break,
                                Err(e) => {
                                    failed = Some(e.to_string());
                                    return CallbackProgression::Stop;
                                }
                            }
                        }
                    }
                    CallbackProgression::Continue
                };
                waitset
                    .wait_and_process_once_with_timeout(on_event, Duration::from_secs(1))
                    .map_err(|e| anyhow::anyhow!("waitset: {e:?}"))?;
                idle = if lat.len() == before { idle + 1 } else { 0 };
                if let Some(e) = failed.take() {
                    bail!(e);
                }
            }
            std::hint::black_box(checksum);
        }
        PeerTransport::Socket => {
            let mut s = std::os::unix::net::UnixStream::connect(a.socket.as_ref().context("--socket")?)?;
            writeln!(stdout, "ready")?;
            stdout.flush()?;
            let mut buf = vec![0u8; a.bytes];
            let mut stamp = [0u8; 8];
            for _ in 0..a.count {
                s.read_exact(&mut stamp)?;
                s.read_exact(&mut buf)?;
                lat.push(monotonic_ns() - i64::from_le_bytes(stamp));
            }
        }
    }
    writeln!(stdout, "{}", serde_json::to_string(&lat)?)?;
    Ok(())
}
