//! The grid through a real Slurm (issue 13): `scripts/slurm-cluster.sh start` brings up a
//! single-node cluster on this machine (slurmctld, slurmd and munged, no systemd), then
//! `tests/slurm/run_smoke.sh` submits the smoke grid as sbatch arrays with `grid slurm
//! --submit`, waits for them and checks the dependency order, `grid status`, `grid collect`
//! and every file the arrays leave.
//!
//! Needs Debian's `slurm-wlm` and `munge` (`bash scripts/slurm-cluster.sh start` installs and
//! starts them; `.ci/run` does), root, and the `grid` example binary, which the README's test
//! command builds. Without slurmctld this test fails, it does not skip.

mod common;

use common::{example, repo};
use std::ffi::OsStr;
use std::path::PathBuf;
use std::process::{Command, Output};

fn grid_bin() -> PathBuf {
    example("grid")
}

/// Whether `name` is an executable on PATH or in the sbin folders (a user's PATH may lack
/// them).
fn installed(name: &str) -> bool {
    let path = std::env::var_os("PATH").unwrap_or_default();
    std::env::split_paths(&path)
        .chain(["/usr/sbin", "/usr/local/sbin", "/sbin"].map(PathBuf::from))
        .any(|d| d.join(name).is_file())
}

fn show(what: &str, out: &Output) -> String {
    format!(
        "{what}: {}\n--- stdout\n{}\n--- stderr\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

fn bash(script: &str, args: &[&str], envs: &[(&str, &OsStr)]) -> Output {
    Command::new("bash")
        .arg(repo().join(script))
        .args(args)
        .envs(envs.iter().copied())
        .current_dir(repo())
        .output()
        .unwrap_or_else(|e| panic!("running bash {script}: {e}"))
}

#[test]
fn the_smoke_grid_runs_through_a_real_slurm_cluster() {
    assert!(
        installed("slurmctld") && installed("slurmd"),
        "slurmctld/slurmd are not installed: run `bash scripts/slurm-cluster.sh start` (as \
         root; it installs Debian's slurm-wlm and munge and starts a single-node cluster)"
    );
    let grid = grid_bin();

    let start = bash("scripts/slurm-cluster.sh", &["start"], &[]);
    assert!(
        start.status.success(),
        "the Slurm cluster did not start (`bash scripts/slurm-cluster.sh start`)\n{}",
        show("slurm-cluster.sh start", &start)
    );

    let smoke = bash(
        "tests/slurm/run_smoke.sh",
        &[],
        &[("GRID", grid.as_os_str())],
    );
    let text = show("tests/slurm/run_smoke.sh", &smoke);
    assert!(smoke.status.success(), "{text}");
    let stdout = String::from_utf8_lossy(&smoke.stdout);
    assert!(
        stdout.contains("run_smoke: OK: the smoke grid through Slurm"),
        "{text}"
    );
    println!("{}", String::from_utf8_lossy(&start.stdout));
    println!("{stdout}");
}
