//! The paper's Table 2: one cell's finished runs evaluated out of distribution (unseen
//! colours, distracting obstacles) beside in distribution, on the same test episodes.

use candle_core::Device;
use docir_policy::checkpoint::load_policy;
use docir_policy::eval::{evaluate_set, SeedSet};
use docir_policy::obs::Method;
use docir_sim::config::OodMode;
use docir_sim::env::SimEnv;

use super::exec::best_checkpoint;
use super::{read_result, Cell, GridError, GridSpec, RunKey};

/// The variants of Table 2, in its column order, with the paper's DOCIR numbers (Pick,
/// varying target, (3, 2)).
pub const VARIANTS: [(OodMode, &str, f64); 3] = [
    (OodMode::None, "in-distribution", 0.95),
    (OodMode::UnseenColours, "unseen colours", 0.86),
    (OodMode::Distractors, "distracting obstacles", 0.92),
];

/// One run's success under one variant.
#[derive(Debug, Clone, PartialEq)]
pub struct OodRow {
    /// The run.
    pub key: RunKey,
    /// `in-distribution`, `unseen colours` or `distracting obstacles`.
    pub variant: &'static str,
    /// Test episodes.
    pub episodes: usize,
    /// Their successes.
    pub successes: usize,
}

/// Evaluates the best checkpoint of every finished `method` run of `cell` on `episodes` test
/// episodes under each variant of [`VARIANTS`]. `log` gets a line per evaluation.
///
/// # Errors
/// [`GridError::Job`] when a checkpoint cannot be loaded or evaluated; no finished run.
pub fn ood_rows(
    spec: &GridSpec,
    cell: Cell,
    method: Method,
    episodes: usize,
    device: &Device,
    log: &mut dyn FnMut(&str),
) -> Result<Vec<OodRow>, GridError> {
    let err = |k: &RunKey, e: &dyn core::fmt::Display| GridError::Job {
        job: k.to_string(),
        message: e.to_string(),
    };
    let mut rows = Vec::new();
    for k in spec
        .runs()
        .into_iter()
        .filter(|k| k.cell() == cell && k.method == method)
    {
        let dir = spec.run_dir(&k);
        if !read_result(&dir).is_ok_and(|r| r.matches(&k)) {
            log(&format!("{k}: not finished, left out"));
            continue;
        }
        let best = best_checkpoint(&dir).map_err(|e| err(&k, &e))?;
        let (agent, cfg) = load_policy(&best, device).map_err(|e| err(&k, &e))?;
        for (mode, variant, _) in VARIANTS {
            let mut env = cfg.env.clone();
            env.ood = mode;
            let mut envs = (0..episodes.clamp(1, 25))
                .map(|_| SimEnv::new(env.clone()))
                .collect::<Result<Vec<_>, _>>()
                .map_err(|e| err(&k, &e))?;
            let r = evaluate_set(&agent, &mut envs, episodes, SeedSet::Test, 0)
                .map_err(|e| err(&k, &e))?;
            log(&format!(
                "{k}: {variant}: {} / {} successes",
                r.successes, r.episodes
            ));
            rows.push(OodRow {
                key: k,
                variant,
                episodes: r.episodes,
                successes: r.successes,
            });
        }
    }
    if rows.is_empty() {
        return Err(GridError::Invalid(format!(
            "no finished {} run of {} to evaluate",
            method.name(),
            cell.dir_name()
        )));
    }
    Ok(rows)
}

/// `table2.csv`: one row per run and variant.
pub fn ood_csv(rows: &[OodRow]) -> String {
    let mut out = String::from(
        "task,target,cubes,plates,method,seed,variant,test_episodes,test_successes,success\n",
    );
    for r in rows {
        let k = &r.key;
        out.push_str(&format!(
            "{},{},{},{},{},{},{},{},{},{:.4}\n",
            super::task_name(k.task),
            super::target_name(k.target),
            k.cubes,
            k.plates,
            k.method.name(),
            k.seed,
            r.variant,
            r.episodes,
            r.successes,
            r.successes as f64 / r.episodes.max(1) as f64
        ));
    }
    out
}

/// Table 2 in the paper's layout: one column per variant, mean ± std over seeds (their
/// number), the paper's number in brackets.
pub fn ood_markdown(rows: &[OodRow]) -> String {
    let mut head = String::from("| |");
    let mut rule = String::from("|---|");
    let mut line = format!("| {} |", rows.first().map_or("", |r| r.key.method.name()));
    // The paper's numbers are DOCIR's on Pick, varying target, (3, 2).
    let docir = rows.first().is_some_and(|r| {
        let k = &r.key;
        k.method == Method::Docir
            && k.task == docir_sim::config::TaskKind::Pick
            && k.target == docir_sim::config::TargetMode::Varying
            && (k.cubes, k.plates) == (3, 2)
    });
    let episodes = rows.first().map_or(0, |r| r.episodes);
    for (_, variant, paper) in VARIANTS {
        head.push_str(&format!(" {variant} |"));
        rule.push_str("---|");
        let v: Vec<f64> = rows
            .iter()
            .filter(|r| r.variant == variant)
            .map(|r| r.successes as f64 / r.episodes.max(1) as f64)
            .collect();
        let n = v.len() as f64;
        let mean = v.iter().sum::<f64>() / n.max(1.0);
        let std = if v.len() > 1 {
            (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
        } else {
            0.0
        };
        let paper = if docir {
            format!(" [{paper:.2}]")
        } else {
            String::new()
        };
        line.push_str(&format!(" {mean:.2} ± {std:.2} ({}){paper} |", v.len()));
    }
    format!(
        "{head}\n{rule}\n{line}\n\nSuccess of each run's best checkpoint on the same {episodes} \
         test episodes per variant, mean ± std over seeds (their number in parentheses); the \
         paper's number (Pick, varying target, (3, 2)) in brackets.\n"
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use docir_sim::config::{TargetMode, TaskKind};

    #[test]
    fn the_table_has_a_column_per_variant_and_the_papers_numbers_for_its_cell() {
        let key = |seed, cubes, plates| RunKey {
            task: TaskKind::Pick,
            target: TargetMode::Varying,
            cubes,
            plates,
            method: Method::Docir,
            seed,
        };
        let rows: Vec<OodRow> = [(1, [95, 80, 90]), (2, [97, 90, 94])]
            .iter()
            .flat_map(|&(seed, s)| {
                VARIANTS
                    .iter()
                    .zip(s)
                    .map(move |((_, variant, _), successes)| OodRow {
                        key: key(seed, 3, 2),
                        variant,
                        episodes: 100,
                        successes,
                    })
            })
            .collect();
        let md = ood_markdown(&rows);
        assert!(
            md.contains("| docir | 0.96 ± 0.01 (2) [0.95] | 0.85 ± 0.07 (2) [0.86] |"),
            "{md}"
        );
        assert!(md.contains("same 100 test episodes"), "{md}");
        assert_eq!(ood_csv(&rows).lines().count(), 7);
        // Another cell: no paper numbers.
        let other: Vec<OodRow> = rows
            .iter()
            .map(|r| OodRow {
                key: key(r.key.seed, 2, 1),
                ..r.clone()
            })
            .collect();
        assert!(!ood_markdown(&other).contains('['));
    }
}
