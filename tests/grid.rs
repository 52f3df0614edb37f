//! The grid end to end through the local pool: the committed specs parse into the paper's
//! 144 runs and 8 banks; the smoke grid runs Pick → bank → Place to valid results and a
//! collected table; a pool killed with SIGKILL mid-run and started again finishes, leaving
//! the results of the runs that had finished untouched; a corrupt result makes only that run
//! rerun.
//!
//! Uses the `grid` example binary, which the README's test command builds.

mod common;

use common::{example, repo};
use core::time::Duration;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use docir::grid::{read_result, GridSpec, Job, Stage};

fn grid_bin() -> PathBuf {
    example("grid")
}

/// `grid collect --spec SPEC --out OUT`, which must succeed.
fn collect_into(spec: &std::path::Path, out: &std::path::Path) {
    let collect = Command::new(grid_bin())
        .args(["collect", "--spec"])
        .arg(spec)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap();
    assert!(
        collect.status.success(),
        "{}",
        String::from_utf8_lossy(&collect.stderr)
    );
}

#[test]
fn the_committed_specs_are_the_papers_grid_and_a_smoke_grid() {
    let t = GridSpec::load(&repo().join("grids/table1.toml")).unwrap();
    assert_eq!(t.runs().len(), 144);
    assert_eq!(t.stage_jobs(Stage::Pick).len(), 72);
    assert_eq!(t.stage_jobs(Stage::Bank).len(), 8);
    assert_eq!(t.stage_jobs(Stage::Place).len(), 72);
    let s = GridSpec::load(&repo().join("grids/smoke.toml")).unwrap();
    assert_eq!(s.jobs().len(), 3);
    // The ablation figure: Pick varying (3,2), DOCIR and A/B/C, 3 seeds, in Table 1's run
    // directories (so DOCIR's runs are the table's).
    let a = GridSpec::load(&repo().join("grids/ablation.toml")).unwrap();
    assert_eq!(a.runs().len(), 12);
    assert!(a.stage_jobs(Stage::Bank).is_empty());
    let docir = a.runs()[0];
    assert_eq!(a.run_dir(&docir), t.run_dir(&docir));
}

/// The smoke spec with its runs under `dir`.
fn smoke_in(dir: &Path) -> PathBuf {
    let text = std::fs::read_to_string(repo().join("grids/smoke.toml")).unwrap();
    let out = dir.join("runs");
    let text = text
        .replace(
            "out = \"runs/grid/smoke\"",
            &format!("out = {:?}", out.display().to_string()),
        )
        .replace(
            "results = \"runs/grid/smoke-results\"",
            &format!("results = {:?}", dir.join("archive").display().to_string()),
        );
    assert!(
        text.contains("archive"),
        "grids/smoke.toml has no `results` line"
    );
    let path = dir.join("smoke.toml");
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(&path, text).unwrap();
    path
}

/// `grid status`'s summary line.
fn grid_status(spec: &Path) -> serde_json::Value {
    let status = Command::new(grid_bin())
        .args(["status", "--spec"])
        .arg(spec)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&status.stdout);
    serde_json::from_str(text.lines().last().unwrap()).unwrap()
}

/// Every file under `p` (or `p` itself).
fn walk(p: &Path) -> Vec<PathBuf> {
    if p.is_dir() {
        std::fs::read_dir(p)
            .unwrap()
            .flat_map(|e| walk(&e.unwrap().path()))
            .collect()
    } else {
        vec![p.to_path_buf()]
    }
}

fn run_pool(spec: &Path) -> std::process::Output {
    Command::new(grid_bin())
        .args(["run", "--workers", "2", "--spec"])
        .arg(spec)
        .current_dir(repo())
        .output()
        .unwrap()
}

/// Starts a one-worker pool and SIGKILLs it as soon as `file` exists (a run has progress).
fn kill_pool_once(spec_path: &Path, file: &Path) {
    let mut pool = Command::new(grid_bin())
        .args(["run", "--workers", "1", "--spec"])
        .arg(spec_path)
        .current_dir(repo())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let end = Instant::now() + Duration::from_secs(300);
    while !file.exists() {
        assert!(Instant::now() < end, "{} never appeared", file.display());
        std::thread::sleep(Duration::from_millis(20));
    }
    pool.kill().unwrap();
    pool.wait().unwrap();
}

#[test]
fn the_pool_runs_pick_bank_place_survives_sigkill_and_reruns_only_what_is_broken() {
    let dir = std::env::temp_dir().join(format!("docir-grid-pool-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let spec_path = smoke_in(&dir);
    let spec = GridSpec::load(&spec_path).unwrap();
    let jobs = spec.jobs();

    // Start, and SIGKILL the pool once the Pick run has written progress.
    let Job::Train(pick) = jobs[0] else { panic!() };
    let pick_dir = spec.run_dir(&pick);
    kill_pool_once(&spec_path, &pick_dir.join("metrics.csv"));

    // Started again, it finishes everything (an orphaned child is waited for, not raced).
    let out = run_pool(&spec_path);
    assert!(
        out.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    for j in &jobs {
        assert!(spec.is_done(j), "{j} not done");
    }
    let place_key = match jobs[2] {
        Job::Train(k) => k,
        _ => panic!(),
    };
    let pick_result = read_result(&pick_dir).unwrap();
    let place_result = read_result(&spec.run_dir(&place_key)).unwrap();
    assert_eq!(pick_result.env_steps, 256);
    assert_eq!(place_result.test_episodes, 6);
    let log = std::fs::read_to_string(pick_dir.join("log.txt")).unwrap();
    assert!(
        log.contains("resuming") || log.contains("training"),
        "{log}"
    );

    // Killed again mid-Place (Pick finished): the restart finishes with Pick's row as it was.
    let place_dir = spec.run_dir(&place_key);
    let pick_bytes = std::fs::read(pick_dir.join("result.json")).unwrap();
    std::fs::remove_dir_all(&place_dir).unwrap();
    kill_pool_once(&spec_path, &place_dir.join("metrics.csv"));
    let out = run_pool(&spec_path);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(
        std::fs::read(pick_dir.join("result.json")).unwrap(),
        pick_bytes
    );
    assert!(read_result(&place_dir).unwrap().matches(&place_key));

    // A third start does nothing: every result is valid.
    let out = run_pool(&spec_path);
    assert!(out.status.success());
    assert_eq!(read_result(&pick_dir).unwrap(), pick_result);
    assert_eq!(pick_result.reward, "pick/lift-progress");

    // A run trained before the Pick shaping was a setting (no `pick_shaping` in its run.json,
    // no `reward` in its result) had the reward that plateaued: it is moved aside whole and
    // trained again; Place's result is not touched.
    let place_bytes = std::fs::read(place_dir.join("result.json")).unwrap();
    let edit = |file: &Path, f: &dyn Fn(&mut serde_json::Value)| {
        let mut v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(file).unwrap()).unwrap();
        f(&mut v);
        std::fs::write(file, v.to_string()).unwrap();
    };
    edit(&pick_dir.join("run.json"), &|v| {
        v["env"]["task_params"]
            .as_object_mut()
            .unwrap()
            .remove("pick_shaping")
            .unwrap();
    });
    edit(&pick_dir.join("result.json"), &|v| {
        v.as_object_mut().unwrap().remove("reward").unwrap();
    });
    let out = run_pool(&spec_path);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let aside = pick_dir.with_file_name("docir-s1.pick-goal-distance");
    let old: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(aside.join("result.json")).unwrap()).unwrap();
    assert_eq!(old["env_steps"], 256);
    assert!(old.get("reward").is_none());
    let redone = read_result(&pick_dir).unwrap();
    assert!(redone.matches(&pick));
    assert_eq!(redone.reward, "pick/lift-progress");
    let log = std::fs::read_to_string(pick_dir.join("log.txt")).unwrap();
    assert!(
        log.contains("moved to") && log.contains("training"),
        "{log}"
    );
    assert_eq!(
        std::fs::read(place_dir.join("result.json")).unwrap(),
        place_bytes
    );
    let pick_result = redone;

    // A corrupt result reruns that run only; the others are not touched.
    let place_file = spec.run_dir(&place_key).join("result.json");
    let pick_bytes = std::fs::read(pick_dir.join("result.json")).unwrap();
    std::fs::write(&place_file, b"{\"task\": \"pla").unwrap();
    let out = run_pool(&spec_path);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(read_result(&spec.run_dir(&place_key))
        .unwrap()
        .matches(&place_key));
    assert_eq!(
        std::fs::read(pick_dir.join("result.json")).unwrap(),
        pick_bytes
    );

    // status and collect see every run.
    let status = Command::new(grid_bin())
        .args(["status", "--spec"])
        .arg(&spec_path)
        .output()
        .unwrap();
    let last = String::from_utf8_lossy(&status.stdout);
    let summary: serde_json::Value = serde_json::from_str(last.lines().last().unwrap()).unwrap();
    assert_eq!(summary["done"], 2);
    let table = dir.join("results");
    collect_into(&spec_path, &table);
    let csv = std::fs::read_to_string(table.join("smoke.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().collect();
    assert_eq!(rows.len(), 3, "{csv}");
    assert!(
        rows[1].starts_with("pick,varying,2,1,docir,1,256,"),
        "{csv}"
    );
    assert!(
        rows[2].starts_with("place,varying,2,1,docir,1,256,"),
        "{csv}"
    );
    let md = std::fs::read_to_string(table.join("smoke.md")).unwrap();
    assert!(md.contains("[0.95]") && md.contains("[0.81]"), "{md}");
    for cell in ["pick-varying-2c1p", "place-varying-2c1p"] {
        let png = table.join("smoke/curves").join(format!("{cell}.png"));
        assert!(
            std::fs::metadata(&png).unwrap().len() > 1000,
            "{}",
            png.display()
        );
    }

    // A fresh checkout: no run directories, only the committed archive. `status` and
    // `collect` read the archive: the table keeps every row and its figures.
    std::fs::remove_dir_all(dir.join("runs")).unwrap();
    let status = grid_status(&spec_path);
    assert_eq!(status["done"], 2, "{status}");
    let png = table.join("smoke/curves/place-varying-2c1p.png");
    std::fs::remove_file(&png).unwrap();
    collect_into(&spec_path, &table);
    assert_eq!(
        std::fs::read_to_string(table.join("smoke.csv")).unwrap(),
        csv,
        "a fresh checkout's collect changed the table"
    );
    assert_eq!(std::fs::read_to_string(table.join("smoke.md")).unwrap(), md);
    assert!(std::fs::metadata(&png).is_ok_and(|m| m.len() > 1000));
    // With a run missing from both, collect refuses to replace the table with fewer rows,
    // says why, and writes nothing.
    let archived = dir.join("archive/smoke/runs");
    let place_json = std::fs::read_dir(&archived)
        .unwrap()
        .map(|e| e.unwrap().path())
        .flat_map(|p| walk(&p))
        .find(|p| p.to_string_lossy().contains("place"))
        .unwrap();
    let place_bytes = std::fs::read(&place_json).unwrap();
    std::fs::remove_file(&place_json).unwrap();
    assert_eq!(grid_status(&spec_path)["done"], 1);
    let refused = Command::new(grid_bin())
        .args(["collect", "--spec"])
        .arg(&spec_path)
        .arg("--out")
        .arg(&table)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success(), "collect replaced 2 rows by 1");
    assert!(
        err.contains("lists 2 finished runs and only 1"),
        "no reason given: {err}"
    );
    assert_eq!(
        std::fs::read_to_string(table.join("smoke.csv")).unwrap(),
        csv
    );
    assert_eq!(std::fs::read_to_string(table.join("smoke.md")).unwrap(), md);
    std::fs::write(&place_json, place_bytes).unwrap();
    // The pool restores the results and the bank and trains nothing.
    let out = run_pool(&spec_path);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(read_result(&pick_dir).unwrap(), pick_result);
    assert!(
        !pick_dir.join("metrics.csv").exists(),
        "a restored run was trained again"
    );
    for j in &jobs {
        assert!(spec.is_done(j), "{j} not restored");
    }
    // Its figures come from the archived curves (there are no metrics in the run directories).
    let fresh = dir.join("results-fresh");
    collect_into(&spec_path, &fresh);
    for cell in ["pick-varying-2c1p", "place-varying-2c1p"] {
        let png = fresh.join("smoke/curves").join(format!("{cell}.png"));
        assert!(
            std::fs::metadata(&png).is_ok_and(|m| m.len() > 1000),
            "{} not drawn from the archive",
            png.display()
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_bad_spec_is_one_clear_error_before_anything_starts() {
    let dir = std::env::temp_dir().join(format!("docir-grid-bad-{}", std::process::id()));
    let spec = smoke_in(&dir);
    let text = std::fs::read_to_string(&spec).unwrap();
    for (from, to, want) in [
        (
            "methods = [\"docir\"]",
            "methods = [\"docir\", \"dokir\"]",
            "unknown method",
        ),
        ("seeds = [1]", "seeds = []", "`seeds` is empty"),
        ("pick = 256", "pick = 0", "budget.pick is 0"),
        ("threads = 1", "threads = 1\nworkerz = 2", "workerz"),
    ] {
        std::fs::write(&spec, text.replace(from, to)).unwrap();
        let out = run_pool(&spec);
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(want), "{want}: {err}");
        assert!(!dir.join("runs").exists(), "something started");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
