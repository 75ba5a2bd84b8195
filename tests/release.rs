//! `release/build.sh`'s gate on the binary it ships: a binary that needs a newer glibc symbol
//! than the release promises is refused, one within it passes and is started. (The release
//! build itself, about 25 minutes cold, is run by hand: README, "On nodes without Rust".)

mod common;

use std::path::Path;
use std::process::Command;

/// `GLIBC=glibc bash release/build.sh --check BIN`: (exit success, stdout + stderr).
fn check(bin: &str, glibc: &str) -> (bool, String) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("release/build.sh");
    let out = Command::new("bash")
        .arg(&script)
        .args(["--check", bin])
        .env("GLIBC", glibc)
        .output()
        .unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    (out.status.success(), text)
}

#[test]
fn the_release_gate_refuses_a_binary_that_needs_a_newer_glibc() {
    if !common::require_program("objdump", "apt-get install binutils") {
        return;
    }
    let bin = env!("CARGO_BIN_EXE_x0");
    // This test's x0 was built against the host's glibc (2.36 on Debian 12): it uses symbols
    // newer than 2.17, and none newer than the host's own.
    let (ok, text) = check(bin, "2.17");
    assert!(!ok, "{text}");
    assert!(text.contains("newer than 2.17"), "{text}");
    let needed: String = text
        .split("needs glibc ")
        .nth(1)
        .and_then(|t| t.split(',').next())
        .unwrap()
        .to_string();
    let (ok, text) = check(bin, &needed);
    assert!(ok, "{text}");
    assert!(text.contains(&format!("needs glibc >= {needed}")), "{text}");
}
