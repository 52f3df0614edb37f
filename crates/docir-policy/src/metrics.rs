//! `metrics.csv`: one row per PPO iteration, CleanRL's metric keys as columns.
//!
//! A resumed run first [`repair`]s the file: a torn last line (no trailing newline, or the
//! wrong number of cells, or a cell that is not a number: a write cut short by a kill) is
//! dropped with a note, a corrupt line anywhere else is refused
//! ([`PolicyError::CorruptMetrics`]), and the rows logged after the resumed checkpoint's
//! step (redone by the resumed run) are dropped, so that the file holds one series. It then
//! appends under the existing header; [`MetricsLog::open`] refuses a file ending in a torn
//! line rather than append after it. [`MetricsLog::sync`] fsyncs the rows (training does
//! before every checkpoint save).

use alloc::string::{String, ToString};
use alloc::vec::Vec;
use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

use crate::ppo::Metrics;
use crate::{PolicyError, Result};

/// Columns written after the iteration metrics, empty in rows without an evaluation.
pub const EVAL_KEYS: [&str; 4] = [
    "eval/success_rate",
    "eval/mean_return",
    "eval/mean_length",
    "eval/episodes",
];

/// An append-only CSV log.
#[derive(Debug)]
pub struct MetricsLog {
    path: PathBuf,
    columns: Vec<String>,
    file: File,
}

impl MetricsLog {
    /// Opens `path` for appending, reusing its header if it has one; otherwise the header
    /// is written with the first row.
    ///
    /// # Errors
    /// I/O errors naming the file; [`PolicyError::CorruptMetrics`] when the file does not end
    /// with a newline (a torn last line: [`repair`] it first).
    pub fn open(path: &Path) -> Result<Self> {
        if let Ok(bytes) = std::fs::read(path) {
            if bytes.last().is_some_and(|&b| b != b'\n') {
                return Err(PolicyError::CorruptMetrics {
                    path: path.to_path_buf(),
                    line: bytes.iter().filter(|&&b| b == b'\n').count() + 1,
                    what: "the file ends in a torn line: repair it first (metrics::repair)"
                        .to_string(),
                });
            }
        }
        let columns = if path.exists() {
            let f = File::open(path).map_err(|e| PolicyError::io(path, e))?;
            let mut line = String::new();
            BufReader::new(f)
                .read_line(&mut line)
                .map_err(|e| PolicyError::io(path, e))?;
            line.trim_end()
                .split(',')
                .filter(|s| !s.is_empty())
                .map(ToString::to_string)
                .collect()
        } else {
            Vec::new()
        };
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(|e| PolicyError::io(path, e))?;
        Ok(Self {
            path: path.to_path_buf(),
            columns,
            file,
        })
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends one row (keys not in the header are dropped; missing ones are empty).
    ///
    /// # Errors
    /// I/O errors.
    pub fn append(&mut self, row: &Metrics) -> Result<()> {
        let mut text = String::new();
        if self.columns.is_empty() {
            self.columns = row
                .keys()
                .filter(|k| !EVAL_KEYS.contains(&k.as_str()))
                .cloned()
                .collect();
            self.columns.extend(EVAL_KEYS.iter().map(|s| s.to_string()));
            text.push_str(&self.columns.join(","));
            text.push('\n');
        }
        let cells: Vec<String> = self
            .columns
            .iter()
            .map(|c| match row.get(c) {
                Some(v) if v.is_finite() => alloc::format!("{v}"),
                _ => String::new(),
            })
            .collect();
        text.push_str(&cells.join(","));
        text.push('\n');
        self.file
            .write_all(text.as_bytes())
            .and_then(|()| self.file.flush())
            .map_err(|e| PolicyError::io(&self.path, e))
    }
}

impl MetricsLog {
    /// Fsyncs the rows appended so far.
    ///
    /// # Errors
    /// I/O errors.
    pub fn sync(&self) -> Result<()> {
        self.file
            .sync_data()
            .map_err(|e| PolicyError::io(&self.path, e))
    }
}

/// Data rows of a metrics file (non-blank lines after the header, torn ones included); 0
/// for a missing file.
///
/// # Errors
/// I/O errors.
pub fn count_rows(path: &Path) -> Result<usize> {
    if !path.exists() {
        return Ok(0);
    }
    let bytes = std::fs::read(path).map_err(|e| PolicyError::io(path, e))?;
    Ok(bytes
        .split(|&b| b == b'\n')
        .skip(1)
        .filter(|l| l.iter().any(|b| !b.is_ascii_whitespace()))
        .count())
}

/// Checks one data line against the header's column count: `Ok(global_step)` (NaN when
/// the row has none), or what is wrong with it.
fn check_line(columns: &[&str], line: &str) -> core::result::Result<f64, String> {
    let cells: Vec<&str> = line.split(',').collect();
    if cells.len() != columns.len() {
        return Err(alloc::format!(
            "{} cells, the header has {}",
            cells.len(),
            columns.len()
        ));
    }
    let mut step = f64::NAN;
    for (c, cell) in columns.iter().zip(&cells) {
        if cell.is_empty() {
            continue;
        }
        let v: f64 = cell
            .parse()
            .map_err(|_| alloc::format!("{c} = {cell:?} is not a number"))?;
        if *c == "global_step" {
            step = v;
        }
    }
    Ok(step)
}

/// Repairs `path` for a run resuming from a checkpoint at env step `resume_step` (`None`:
/// only the torn line): a torn last line is dropped; with a step, rows of an earlier series
/// that a later one redid (as [`dedup_resumed`]) and rows after `resume_step` are dropped
/// too, so that appending continues one series. The file is rewritten (to a temporary
/// file, fsynced, renamed) only when something is dropped. Returns one note per repair, for
/// the person running it; none when the file was sound.
///
/// # Errors
/// [`PolicyError::CorruptMetrics`] for a malformed line other than the last (nothing is
/// rewritten); I/O errors.
pub fn repair(path: &Path, resume_step: Option<u64>) -> Result<Vec<String>> {
    if !path.exists() {
        return Ok(Vec::new());
    }
    let bytes = std::fs::read(path).map_err(|e| PolicyError::io(path, e))?;
    let text = String::from_utf8_lossy(&bytes);
    let lines: Vec<&str> = text.split_inclusive('\n').collect();
    let name = path.display();
    let mut notes = Vec::new();
    let Some((&header, body)) = lines.split_first() else {
        return Ok(notes);
    };
    if !header.ends_with('\n') {
        // Killed while writing the header: there are no rows.
        std::fs::remove_file(path).map_err(|e| PolicyError::io(path, e))?;
        notes.push(alloc::format!("{name}: removed a torn header (no rows)"));
        return Ok(notes);
    }
    let header = header.trim_end_matches('\n');
    let columns: Vec<&str> = header.split(',').collect();
    // (global_step, raw line) of every sound data row.
    let mut rows: Vec<(f64, &str)> = Vec::with_capacity(body.len());
    let mut changed = false;
    for (k, raw) in body.iter().enumerate() {
        let number = k + 2;
        let last = k + 1 == body.len();
        let line = raw.trim_end_matches('\n');
        if line.trim().is_empty() {
            changed = true;
            continue;
        }
        let checked = if raw.ends_with('\n') {
            check_line(&columns, line)
        } else {
            Err("no trailing newline".to_string())
        };
        match checked {
            Ok(step) => rows.push((step, raw)),
            Err(what) if last => {
                changed = true;
                notes.push(alloc::format!(
                    "{name}: dropped a torn last line (line {number}: {what})"
                ));
            }
            Err(what) => {
                return Err(PolicyError::CorruptMetrics {
                    path: path.to_path_buf(),
                    line: number,
                    what,
                })
            }
        }
    }
    if let Some(resume) = resume_step {
        let resume = resume as f64;
        let mut kept: Vec<(f64, &str)> = Vec::with_capacity(rows.len());
        let mut superseded = 0usize;
        for &(step, raw) in &rows {
            while kept.last().is_some_and(|&(s, _)| s >= step) {
                kept.pop();
                superseded += 1;
            }
            kept.push((step, raw));
        }
        let before = kept.len();
        kept.retain(|&(s, _)| s <= resume);
        let after_step = before - kept.len();
        if superseded > 0 {
            notes.push(alloc::format!(
                "{name}: dropped {superseded} rows of an earlier series that a later one redid"
            ));
        }
        if after_step > 0 {
            notes.push(alloc::format!(
                "{name}: dropped {after_step} rows logged after the resumed checkpoint's step \
                 {resume} (the resumed run redoes them)"
            ));
        }
        changed |= superseded + after_step > 0;
        rows = kept;
    }
    if changed {
        let mut out = String::with_capacity(bytes.len());
        out.push_str(header);
        out.push('\n');
        for (_, raw) in &rows {
            out.push_str(raw);
        }
        let tmp = path.with_extension("csv.tmp");
        {
            let mut f = File::create(&tmp).map_err(|e| PolicyError::io(&tmp, e))?;
            f.write_all(out.as_bytes())
                .and_then(|()| f.sync_all())
                .map_err(|e| PolicyError::io(&tmp, e))?;
        }
        std::fs::rename(&tmp, path).map_err(|e| PolicyError::io(path, e))?;
        if let Some(dir) = path.parent() {
            crate::checkpoint::sync_dir(if dir.as_os_str().is_empty() {
                Path::new(".")
            } else {
                dir
            })?;
        }
    }
    Ok(notes)
}

/// Reads a metrics file back (empty cells are absent keys).
///
/// # Errors
/// I/O errors; [`PolicyError::Format`] for a non-numeric cell.
pub fn read_metrics(path: &Path) -> Result<Vec<Metrics>> {
    let text = std::fs::read_to_string(path).map_err(|e| PolicyError::io(path, e))?;
    let mut lines = text.lines();
    let Some(header) = lines.next() else {
        return Ok(Vec::new());
    };
    let columns: Vec<&str> = header.split(',').collect();
    let mut rows = Vec::new();
    for (n, line) in lines.enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let mut row = BTreeMap::new();
        for (c, cell) in columns.iter().zip(line.split(',')) {
            if cell.is_empty() {
                continue;
            }
            let v: f64 = cell.parse().map_err(|_| {
                PolicyError::format(path, alloc::format!("line {}: {c} = {cell:?}", n + 2))
            })?;
            row.insert((*c).to_string(), v);
        }
        rows.push(row);
    }
    Ok(rows)
}

/// Rows as one continuous run: when a resumed run logged a `global_step` at or below an
/// earlier row's (iterations redone after a kill), the later rows replace the earlier.
pub fn dedup_resumed(rows: &[Metrics]) -> Vec<Metrics> {
    let mut out: Vec<Metrics> = Vec::with_capacity(rows.len());
    for r in rows {
        let step = r.get("global_step").copied().unwrap_or(f64::NAN);
        while out
            .last()
            .and_then(|l| l.get("global_step"))
            .is_some_and(|&s| s >= step)
        {
            out.pop();
        }
        out.push(r.clone());
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(alloc::format!(
            "docir-metrics-{name}-{}",
            std::process::id()
        ));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    const HEADER: &str = "global_step,iteration,charts/x,eval/success_rate\n";

    fn rows_text(steps: impl IntoIterator<Item = u64>) -> String {
        steps
            .into_iter()
            .map(|s| alloc::format!("{s},{},{}.5,\n", s / 64, s))
            .collect()
    }

    fn steps(path: &Path) -> Vec<f64> {
        read_metrics(path)
            .unwrap()
            .iter()
            .map(|r| r["global_step"])
            .collect()
    }

    #[test]
    fn a_torn_last_line_is_dropped_with_a_note_and_blocks_appending_until_then() {
        let d = dir("torn");
        let path = d.join("metrics.csv");
        let good = alloc::format!("{HEADER}{}", rows_text([64, 128, 192]));
        for torn in [
            "256,4,25",           // cut mid-line: no newline
            "256,4,256.5,\n",     // a whole row: kept
            "256,4\n",            // too few cells
            "256,4,25x.5,\n",     // not a number
            "256,4,256.5,,7,8\n", // too many cells
        ] {
            std::fs::write(&path, alloc::format!("{good}{torn}")).unwrap();
            let sound = torn == "256,4,256.5,\n";
            if !torn.ends_with('\n') {
                // Appending after a half line would glue two rows together: refused.
                let err = MetricsLog::open(&path).unwrap_err();
                assert!(
                    matches!(err, PolicyError::CorruptMetrics { line: 5, .. }),
                    "{err:?}"
                );
            }
            let notes = repair(&path, None).unwrap();
            if sound {
                assert!(notes.is_empty(), "{notes:?}");
                assert_eq!(steps(&path), [64.0, 128.0, 192.0, 256.0]);
                continue;
            }
            assert_eq!(notes.len(), 1, "{torn:?}: {notes:?}");
            assert!(notes[0].contains("torn last line (line 5"), "{notes:?}");
            assert_eq!(std::fs::read_to_string(&path).unwrap(), good, "{torn:?}");
            // Repaired: appending works and continues the file.
            let mut log = MetricsLog::open(&path).unwrap();
            let mut m = Metrics::new();
            m.insert("global_step".into(), 256.0);
            log.append(&m).unwrap();
            log.sync().unwrap();
            assert_eq!(steps(&path), [64.0, 128.0, 192.0, 256.0]);
        }
        // A header torn before any row: the file goes (there is nothing to keep).
        std::fs::write(&path, "global_step,itera").unwrap();
        let notes = repair(&path, Some(0)).unwrap();
        assert!(notes[0].contains("torn header"), "{notes:?}");
        assert!(!path.exists());
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn a_corrupt_middle_line_is_refused_and_left_alone() {
        let d = dir("middle");
        let path = d.join("metrics.csv");
        for bad in ["128,2\n", "128,2,oops,\n", "12\u{fffd}8,2,3,\n"] {
            let text = alloc::format!("{HEADER}{}{bad}{}", rows_text([64]), rows_text([192]));
            std::fs::write(&path, &text).unwrap();
            let err = repair(&path, Some(192)).unwrap_err();
            match &err {
                PolicyError::CorruptMetrics { line, .. } => assert_eq!(*line, 3, "{bad:?}"),
                other => panic!("{bad:?}: expected CorruptMetrics, got {other:?}"),
            }
            assert!(err.to_string().contains("line 3"), "{err}");
            assert_eq!(std::fs::read_to_string(&path).unwrap(), text);
        }
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn resuming_cuts_the_rows_back_to_the_checkpoint_into_one_series() {
        let d = dir("cut");
        let path = d.join("metrics.csv");
        // Killed at step 448 with the checkpoint at 320: rows 384 and 448 are redone.
        std::fs::write(
            &path,
            alloc::format!("{HEADER}{}", rows_text((1..=7).map(|i| i * 64))),
        )
        .unwrap();
        let notes = repair(&path, Some(320)).unwrap();
        assert_eq!(steps(&path), [64.0, 128.0, 192.0, 256.0, 320.0]);
        assert!(
            notes
                .iter()
                .any(|n| n.contains("dropped 2 rows logged after")),
            "{notes:?}"
        );
        // Nothing to cut: untouched, no notes.
        assert!(repair(&path, Some(320)).unwrap().is_empty());
        // A second series appended by a run that restarted from 0 (the old bug), the
        // checkpoint in it: the first series' superseded rows go.
        std::fs::write(
            &path,
            alloc::format!(
                "{HEADER}{}{}",
                rows_text((1..=5).map(|i| i * 64)),
                rows_text((1..=3).map(|i| i * 64))
            ),
        )
        .unwrap();
        let notes = repair(&path, Some(128)).unwrap();
        assert_eq!(steps(&path), [64.0, 128.0]);
        assert_eq!(notes.len(), 2, "{notes:?}");
        assert_eq!(count_rows(&path).unwrap(), 2);
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn append_keeps_header_and_old_rows() {
        let dir = std::env::temp_dir().join(alloc::format!("docir-metrics-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("metrics.csv");
        let row = |s: f64| {
            let mut m = Metrics::new();
            m.insert("global_step".into(), s);
            m.insert("charts/success_rate".into(), s / 10.0);
            m
        };
        let mut log = MetricsLog::open(&path).unwrap();
        log.append(&row(1.0)).unwrap();
        log.append(&row(2.0)).unwrap();
        drop(log);
        // A resumed run redoes step 2 and goes on.
        let mut log = MetricsLog::open(&path).unwrap();
        let mut r = row(2.0);
        r.insert("eval/success_rate".into(), 0.5);
        log.append(&r).unwrap();
        log.append(&row(3.0)).unwrap();
        let rows = read_metrics(&path).unwrap();
        assert_eq!(rows.len(), 4);
        let d = dedup_resumed(&rows);
        let steps: Vec<f64> = d.iter().map(|r| r["global_step"]).collect();
        assert_eq!(steps, [1.0, 2.0, 3.0]);
        assert_eq!(d[1].get("eval/success_rate"), Some(&0.5));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
