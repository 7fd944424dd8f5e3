//! `include/dstcalib.h` against the Rust types: gcc computes every size, alignment and field
//! offset that `layout_table()` lists, and they must agree. Bug caught: a field added,
//! reordered or resized on one side only (a C stack would misread every sample).

use std::process::Command;

#[test]
fn c_header_matches_rust_layouts() {
    let table = ipc_schemas::layout_table();
    let dir = tempfile::tempdir().unwrap();
    let mut c = String::from("#include <stdio.h>\n#include <stddef.h>\n#include \"dstcalib.h\"\nint main(void) {\n");
    for (name, _) in &table {
        let expr = if let Some(ty) = name.strip_prefix("sizeof(").and_then(|s| s.strip_suffix(')')) {
            format!("sizeof({ty})")
        } else if let Some(ty) = name.strip_prefix("alignof(").and_then(|s| s.strip_suffix(')')) {
            format!("_Alignof({ty})")
        } else {
            let (ty, field) = name.split_once('.').unwrap();
            format!("offsetof({ty}, {field})")
        };
        c.push_str(&format!("  printf(\"%s %zu\\n\", \"{name}\", (size_t)({expr}));\n"));
    }
    c.push_str("  printf(\"version %u\\n\", DSTCALIB_SCHEMA_VERSION);\n");
    c.push_str("  printf(\"max_points %u\\n\", DSTCALIB_MAX_SCAN_POINTS);\n");
    c.push_str("  printf(\"reason %d\\n\", DSTCALIB_REASON_BYTES);\n  return 0;\n}\n");
    let src = dir.path().join("layout.c");
    std::fs::write(&src, c).unwrap();
    let exe = dir.path().join("layout");
    let include = concat!(env!("CARGO_MANIFEST_DIR"), "/include");
    let out = Command::new("gcc")
        .args(["-std=c11", "-Wall", "-Werror", "-I", include, "-o"])
        .arg(&exe)
        .arg(&src)
        .output()
        .expect("gcc must be installed for this test");
    assert!(out.status.success(), "gcc failed:\n{}", String::from_utf8_lossy(&out.stderr));
    let run = Command::new(&exe).output().unwrap();
    let text = String::from_utf8(run.stdout).unwrap();
    let got: std::collections::HashMap<&str, usize> =
        text.lines().map(|l| l.rsplit_once(' ').map(|(k, v)| (k, v.parse().unwrap())).unwrap()).collect();
    let mut bad = Vec::new();
    for (name, rust) in &table {
        if got[name] != *rust {
            bad.push(format!("{name}: Rust {rust}, C {}", got[name]));
        }
    }
    assert!(bad.is_empty(), "layout mismatches:\n{}", bad.join("\n"));
    assert_eq!(got["version"], ipc_schemas::SCHEMA_VERSION as usize);
    assert_eq!(got["max_points"], ipc_schemas::MAX_SCAN_POINTS);
    assert_eq!(got["reason"], ipc_schemas::REASON_BYTES);
    assert!(table.len() > 50, "the table covers every field ({} entries)", table.len());
}

/// `dstcalib_state_text` (C) names every state code as `state_text` (Rust) does. Bug caught: a
/// C stack printing a warming-up estimate as "refused" (the C example once did) or a state added
/// on one side only.
#[test]
fn c_state_names_match_rust() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("states.c");
    std::fs::write(
        &src,
        "#include <stdio.h>\n#include \"dstcalib.h\"\nint main(void) {\n  for (uint32_t s = 0; s < 5; s++) printf(\"%s\\n\", dstcalib_state_text(s));\n  return 0;\n}\n",
    )
    .unwrap();
    let exe = dir.path().join("states");
    let include = concat!(env!("CARGO_MANIFEST_DIR"), "/include");
    let out = Command::new("gcc")
        .args(["-std=c11", "-Wall", "-Werror", "-I", include, "-o"])
        .arg(&exe)
        .arg(&src)
        .output()
        .expect("gcc must be installed for this test");
    assert!(out.status.success(), "gcc failed:\n{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8(Command::new(&exe).output().unwrap().stdout).unwrap();
    let rust: Vec<&str> = (0..5).map(ipc_schemas::state_text).collect();
    assert_eq!(text.lines().collect::<Vec<_>>(), rust);
}
