//! `dstcalib run`, the README's main command: five stage processes on the default synthetic
//! stream. Bug caught: a stage that does not start, dies, or never gets data (all five must
//! report, frames must flow end to end), or a run that leaves shared memory behind.

#[test]
fn run_starts_five_stages_and_reports_each() {
    let tmp = tempfile::tempdir().unwrap();
    let json = tmp.path().join("run.json");
    let prefix = format!("dstcalib_t_{}_run_", std::process::id());
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_dstcalib"))
        .args(["run", "--duration", "90", "--window", "5", "--prefix", &prefix, "--json"])
        .arg(&json)
        .arg("--out")
        .arg(tmp.path().join("run"))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(matches!(o.status.code(), Some(0 | 3)), "{stdout}\n{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    for s in ["ingest", "depth", "refine", "infer", "average"] {
        let st = &v["stages"][s]["stage"];
        assert!(st["sent"].as_u64().unwrap_or(0) > 0, "{s} sent nothing: {v}");
        assert!(v["stages"][s]["pid"].as_u64().is_some(), "{s}: {v}");
    }
    assert!(v["frames"].as_u64().unwrap() >= 5, "{v}");
    assert!(v["windows"].as_u64().unwrap() >= 1, "no window finished: {stdout}");
    assert!(v["e_r_deg"].as_f64().is_some() && v["initial_e_r_deg"].as_f64().is_some(), "{v}");
    assert!(stdout.contains("window   1"), "{stdout}");
    for s in ["ingest", "depth", "refine", "infer", "average"] {
        assert!(v["memory"][s]["max_kb"].as_u64().unwrap_or(0) > 1000, "{s} reported no resident set: {v}");
    }
    // `status` on the finished run: the stages' counters and the result, no live nodes.
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_dstcalib"))
        .args(["status", "--json", "--run-dir"])
        .arg(tmp.path().join("run"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let st: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(st["prefix"], prefix.as_str(), "{st}");
    assert!(st["stages"]["refine"]["sent"].as_u64().unwrap() > 0, "{st}");
    assert!(st["stages"]["refine"]["input_age_ms"]["depth/relative"]["p50"].as_f64().unwrap() > 0.0, "{st}");
    assert!(!st["stages"]["ingest"]["alive"].as_bool().unwrap(), "a stage outlived the run: {st}");
    assert!(st["nodes"].as_array().unwrap().is_empty(), "{st}");
    assert!(st["result"]["windows"].as_u64().unwrap() >= 1, "{st}");
    let left = dstcalib_ipc::files_of_prefix(&prefix);
    assert!(left.is_empty(), "shared memory left behind: {left:?}");
}
