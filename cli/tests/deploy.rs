//! The files in deploy/. Bugs caught: a shipped deploy file that no longer parses or whose
//! stage flags went stale after a CLI change, and an `iceoryx2.toml` for external stacks
//! that no longer matches the iceoryx2 config our processes use (a C++ process with a
//! different prefix or root path never sees our services).

use std::path::Path;

const BIN: &str = env!("CARGO_BIN_EXE_dstcalib");
const DEPLOY: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy");

#[test]
fn every_shipped_deploy_file_is_valid() {
    let mut n = 0;
    for e in std::fs::read_dir(DEPLOY).unwrap().flatten() {
        let p = e.path();
        if p.extension().is_none_or(|x| x != "toml") || p.file_name().unwrap() == "iceoryx2.toml" {
            continue;
        }
        let o = std::process::Command::new(BIN)
            .args(["launch", "--check", "--deploy"])
            .arg(&p)
            .current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
            .output()
            .unwrap();
        assert!(o.status.success(), "{}: {}", p.display(), String::from_utf8_lossy(&o.stderr));
        assert!(String::from_utf8_lossy(&o.stdout).contains("valid"), "{}", p.display());
        n += 1;
    }
    assert!(n >= 3, "expected the synthetic, KITTI replay and external-stack deploys, found {n}");
}

#[test]
fn iceoryx2_toml_is_the_config_our_processes_use() {
    let ours = dstcalib_ipc::config("dstcalib_front_").unwrap();
    let path = Path::new(DEPLOY).join("iceoryx2.toml");
    if std::env::var_os("DSTCALIB_UPDATE_GOLDEN").is_some() {
        let header = "# iceoryx2 0.10 config for a stack that talks to the dstcalib pipeline of\n\
                      # deploy/external-stack.toml (prefix dstcalib_front_). dstcalib's own processes never\n\
                      # read config files (the prefix comes from --prefix / the deploy file); this file is\n\
                      # what the other side loads: Config::from_file in Rust, iox2_config_from_file in C/C++.\n\
                      # Generated, and kept in step by tests/deploy.rs (DSTCALIB_UPDATE_GOLDEN=1 rewrites it).\n\n";
        std::fs::write(&path, format!("{header}{}", toml::to_string_pretty(&ours).unwrap())).unwrap();
    }
    let text = std::fs::read_to_string(&path).unwrap();
    let theirs: iceoryx2::config::Config = toml::from_str(&text).unwrap();
    assert_eq!(theirs, ours, "deploy/iceoryx2.toml is stale: rerun this test with DSTCALIB_UPDATE_GOLDEN=1");
}
