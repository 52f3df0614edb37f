//! The `segment` command line end to end: the simulator's frames exported per camera, then
//! one segmenter fine-tuned on both cameras' folders at once (the paper fine-tunes one ViT-S
//! on the base and the wrist camera's images); a folder of another frame size is refused with
//! its file named, and nothing is written.
//!
//! Uses the `segment` example binary, which the README's test command builds.

mod common;

use std::path::Path;
use std::process::{Command, Output};

fn segment(args: &[&str]) -> Output {
    Command::new(common::example("segment"))
        .args(args)
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .unwrap()
}

/// Its output (stdout, then stderr), which must be a success.
fn ok(out: &Output) -> String {
    let text = format!(
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "{text}");
    text
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn one_segmenter_fine_tunes_on_both_cameras_folders() {
    let dir = std::env::temp_dir().join(format!("docir-segment-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (sim, big, out) = (dir.join("sim"), dir.join("big"), dir.join("model"));
    ok(&segment(&[
        "export-sim",
        "--out",
        s(&sim),
        "--frames",
        "12",
        "--size",
        "32",
    ]));
    ok(&segment(&[
        "export-sim",
        "--out",
        s(&big),
        "--frames",
        "2",
        "--size",
        "48",
        "--camera",
        "base",
    ]));
    let (base, wrist) = (sim.join("base"), sim.join("wrist"));
    let log = ok(&segment(&[
        "finetune",
        "--data",
        s(&base),
        "--data",
        s(&wrist),
        "--out",
        s(&out),
        "--epochs",
        "1",
        "--batch",
        "8",
    ]));
    // 12 frames from each camera: 22 to train on and 2 held out (--held-out 0.1).
    assert!(
        log.contains("training 22 frames (32x32), holding out 2"),
        "{log}"
    );
    for f in [
        "model.safetensors",
        "config.json",
        "classes.toml",
        "metrics.csv",
    ] {
        assert!(out.join(f).is_file(), "{f} missing in {}", out.display());
    }
    // Frames of another size in the second folder: an error naming its first image.
    let refused = dir.join("refused");
    let e = segment(&[
        "finetune",
        "--data",
        s(&base),
        "--data",
        s(&big.join("base")),
        "--out",
        s(&refused),
        "--epochs",
        "1",
    ]);
    let err = String::from_utf8_lossy(&e.stderr);
    assert!(!e.status.success());
    assert!(
        err.contains("00000.png") && err.contains("48x48") && err.contains("expected 32x32"),
        "{err}"
    );
    assert!(
        !refused.exists(),
        "a refused run wrote {}",
        refused.display()
    );
    let _ = std::fs::remove_dir_all(&dir);
}
