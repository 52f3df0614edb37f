//! Checkpoints: a directory holding
//!
//! * `model.safetensors`: the network's variables under their `vb.pp` names;
//! * `config.json`: the [`PolicyConfig`] (network + observation spec) and the simulator's
//!   `EnvConfig` it was trained on, enough to rebuild and evaluate it;
//! * for training checkpoints, `optimizer.safetensors` (Adam moments) and `state.json`
//!   ([`TrainState`]: counters, rng, PPO config), so a killed run resumes where it was.
//!
//! A checkpoint is untrusted input. Loading ([`load_policy`]) validates `config.json`'s
//! sizes against [`crate::limits`] before anything is allocated, compares the weights file's
//! header (every tensor's name, shape and dtype) with what the config implies before the
//! network is built, reporting all mismatches at once, and rejects a weight tensor holding
//! NaN or ±∞ ([`PolicyError::NonFiniteWeight`]).

use alloc::collections::BTreeMap;
use alloc::string::{String, ToString};
use alloc::vec::Vec;
use core::fmt::Write as _;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use docir_sim::config::EnvConfig;
use serde::{Deserialize, Serialize};

use crate::actor_critic::{ActorCritic, PolicyConfig};
use crate::ppo::{Ppo, PpoConfig, RngState};
use crate::{PolicyError, Result};

/// Weights file name.
pub const MODEL_FILE: &str = "model.safetensors";
/// Config file name.
pub const CONFIG_FILE: &str = "config.json";
/// Optimiser state file name.
pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";
/// Training state file name.
pub const STATE_FILE: &str = "state.json";

/// What `config.json` holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointConfig {
    /// The network and its observation spec.
    pub policy: PolicyConfig,
    /// The environment the policy was trained on.
    pub env: EnvConfig,
}

/// Counters and rng of a run, beside its optimiser state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    /// PPO hyperparameters of the run.
    pub ppo: PpoConfig,
    /// Env steps taken.
    pub global_step: u64,
    /// Iterations done.
    pub iteration: u64,
    /// Adam steps taken.
    pub optimizer_steps: u64,
    /// The run's rng.
    pub rng: RngState,
    /// Best evaluation success so far and the step it was measured at.
    pub best_eval: Option<(f64, u64)>,
    /// Wall-clock seconds trained before this checkpoint (summed over resumes).
    pub elapsed_s: f64,
}

fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(value).map_err(|e| PolicyError::format(path, e))?;
    std::fs::write(path, text).map_err(|e| PolicyError::io(path, e))
}

/// Largest JSON file (`config.json`, `state.json`) read, in bytes.
pub const MAX_JSON_BYTES: u64 = 16 << 20;

/// Largest safetensors header read, in bytes (the safetensors crate's own limit).
const MAX_HEADER_BYTES: u64 = 100_000_000;

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T> {
    let len = std::fs::metadata(path)
        .map_err(|e| PolicyError::io(path, e))?
        .len();
    if len > MAX_JSON_BYTES {
        return Err(PolicyError::format(
            path,
            alloc::format!("{len} bytes, more than the limit of {MAX_JSON_BYTES}"),
        ));
    }
    let text = std::fs::read_to_string(path).map_err(|e| PolicyError::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| PolicyError::format(path, e))
}

fn save_tensors(path: &Path, tensors: &HashMap<String, Tensor>) -> Result<()> {
    candle_core::safetensors::save(tensors, path).map_err(|e| PolicyError::Format {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

fn load_tensors(path: &Path, device: &Device) -> Result<HashMap<String, Tensor>> {
    if !path.exists() {
        return Err(PolicyError::io(
            path,
            std::io::Error::new(std::io::ErrorKind::NotFound, "no such file"),
        ));
    }
    candle_core::safetensors::load(path, device).map_err(|e| PolicyError::Format {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

/// Writes the files into a temporary sibling directory and renames it over `dir`, so a
/// kill mid-save never leaves a half-written checkpoint.
fn atomic_dir(dir: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let parent = dir.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(|e| PolicyError::io(parent, e))?;
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "checkpoint".to_string());
    let tmp = parent.join(alloc::format!(".{name}.tmp"));
    let old = parent.join(alloc::format!(".{name}.old"));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(|e| PolicyError::io(&tmp, e))?;
    write(&tmp)?;
    let _ = std::fs::remove_dir_all(&old);
    if dir.exists() {
        std::fs::rename(dir, &old).map_err(|e| PolicyError::io(dir, e))?;
    }
    std::fs::rename(&tmp, dir).map_err(|e| PolicyError::io(dir, e))?;
    let _ = std::fs::remove_dir_all(&old);
    Ok(())
}

/// Saves a policy's weights and config into `dir` (created or replaced).
///
/// # Errors
/// I/O and serialisation errors.
pub fn save_policy(dir: &Path, agent: &ActorCritic, env: &EnvConfig) -> Result<()> {
    atomic_dir(dir, |d| write_policy(d, agent, env))
}

fn write_policy(dir: &Path, agent: &ActorCritic, env: &EnvConfig) -> Result<()> {
    let tensors: HashMap<String, Tensor> = agent
        .named_vars()
        .into_iter()
        .map(|(k, v)| (k, v.as_tensor().clone()))
        .collect();
    save_tensors(&dir.join(MODEL_FILE), &tensors)?;
    write_json(
        &dir.join(CONFIG_FILE),
        &CheckpointConfig {
            policy: agent.config().clone(),
            env: env.clone(),
        },
    )
}

/// Saves a training checkpoint: the policy plus optimiser state and counters.
///
/// # Errors
/// I/O and serialisation errors.
pub fn save_training(
    dir: &Path,
    ppo: &Ppo,
    env: &EnvConfig,
    best_eval: Option<(f64, u64)>,
    elapsed_s: f64,
) -> Result<()> {
    atomic_dir(dir, |d| {
        write_policy(d, &ppo.agent, env)?;
        let moments: HashMap<String, Tensor> = ppo.optimizer.state()?.into_iter().collect();
        let t = ppo.optimizer.steps();
        save_tensors(&d.join(OPTIMIZER_FILE), &moments)?;
        write_json(
            &d.join(STATE_FILE),
            &TrainState {
                ppo: ppo.cfg.clone(),
                global_step: ppo.global_step,
                iteration: ppo.iteration,
                optimizer_steps: t,
                rng: ppo.rng_state(),
                best_eval,
                elapsed_s,
            },
        )
    })
}

/// Reads `config.json` of a checkpoint and validates it: the policy config
/// ([`PolicyConfig::validate`]: every size within [`crate::limits`], the parameter count
/// with checked arithmetic) and the environment config, before anything sized by it is
/// allocated.
///
/// # Errors
/// I/O and parse errors naming the file; [`PolicyError::Config`] naming the file, the field
/// and its value.
pub fn load_config(dir: &Path) -> Result<CheckpointConfig> {
    let path = dir.join(CONFIG_FILE);
    let cfg: CheckpointConfig = read_json(&path)?;
    let invalid =
        |m: &dyn core::fmt::Display| PolicyError::Config(alloc::format!("{}: {m}", path.display()));
    cfg.policy.validate().map_err(|e| match e {
        PolicyError::Config(m) => invalid(&m),
        other => invalid(&other),
    })?;
    cfg.env
        .validate()
        .map_err(|e| invalid(&alloc::format!("env: {e}")))?;
    Ok(cfg)
}

/// One line per missing, unexpected, mis-shaped or mis-typed tensor; `expected` and `found`
/// map names to shape and dtype (as `Debug` prints it: `F32`).
fn shape_report(
    expected: &[(String, Vec<usize>, String)],
    found: &BTreeMap<&str, (Vec<usize>, String)>,
) -> String {
    let mut report = String::new();
    for (name, dims, dtype) in expected {
        match found.get(name.as_str()) {
            None => {
                let _ = writeln!(report, "  missing tensor {name} (expected shape {dims:?})");
            }
            Some((d, _)) if d != dims => {
                let _ = writeln!(
                    report,
                    "  tensor {name}: expected shape {dims:?}, found {d:?}"
                );
            }
            Some((_, t)) if t != dtype => {
                let _ = writeln!(report, "  tensor {name}: expected dtype {dtype}, found {t}");
            }
            Some(_) => {}
        }
    }
    for (k, (d, _)) in found {
        if !expected.iter().any(|(n, _, _)| n == k) {
            let _ = writeln!(report, "  unexpected tensor {k} (shape {d:?})");
        }
    }
    report
}

/// Compares the tensors of a weights file with the variables of `agent`: one line per
/// missing, unexpected or mis-shaped tensor, empty when they match.
pub fn mismatch_report(agent: &ActorCritic, tensors: &HashMap<String, Tensor>) -> String {
    let expected: Vec<(String, Vec<usize>, String)> = agent
        .named_vars()
        .into_iter()
        .map(|(n, v)| {
            let dims = v.dims().to_vec();
            (n, dims, alloc::format!("{:?}", v.dtype()))
        })
        .collect();
    let found = tensors
        .iter()
        .map(|(k, t)| {
            (
                k.as_str(),
                (t.dims().to_vec(), alloc::format!("{:?}", t.dtype())),
            )
        })
        .collect();
    shape_report(&expected, &found)
}

/// Reads the header of a safetensors file (names, dtypes, shapes and offsets of its
/// tensors) without reading the data, and checks the file's length matches it.
///
/// # Errors
/// I/O errors; [`PolicyError::Format`] for a truncated, oversized or malformed header.
pub fn read_weights_header(path: &Path) -> Result<safetensors::tensor::Metadata> {
    use std::io::Read as _;
    let bad = |m: String| PolicyError::format(path, m);
    let mut file = std::fs::File::open(path).map_err(|e| PolicyError::io(path, e))?;
    let file_len = file.metadata().map_err(|e| PolicyError::io(path, e))?.len();
    let mut n = [0u8; 8];
    file.read_exact(&mut n)
        .map_err(|e| PolicyError::io(path, e))?;
    let n = u64::from_le_bytes(n);
    if n > MAX_HEADER_BYTES || n > file_len.saturating_sub(8) {
        return Err(bad(alloc::format!(
            "safetensors header of {n} bytes in a file of {file_len} bytes"
        )));
    }
    let mut header = alloc::vec![0u8; n as usize];
    file.read_exact(&mut header)
        .map_err(|e| PolicyError::io(path, e))?;
    let meta: safetensors::tensor::Metadata =
        serde_json::from_slice(&header).map_err(|e| bad(alloc::format!("header: {e}")))?;
    let want = (meta.data_len() as u64).saturating_add(8 + n);
    if want != file_len {
        return Err(bad(alloc::format!(
            "the header describes {want} bytes but the file has {file_len}"
        )));
    }
    Ok(meta)
}

/// Compares a weights file's header with the variables `cfg` implies
/// ([`PolicyConfig::param_shapes`]), before anything is built or the data is read.
///
/// # Errors
/// [`PolicyError::CheckpointMismatch`] listing every difference; as [`read_weights_header`]
/// and [`PolicyConfig::param_shapes`].
pub fn check_weights_header(cfg: &PolicyConfig, path: &Path) -> Result<()> {
    let meta = read_weights_header(path)?;
    let expected: Vec<(String, Vec<usize>, String)> = cfg
        .param_shapes()?
        .into_iter()
        .map(|(n, d)| (n, d, alloc::format!("{:?}", candle_core::DType::F32)))
        .collect();
    let infos = meta.tensors();
    let found = infos
        .iter()
        .map(|(k, i)| {
            (
                k.as_str(),
                (i.shape.clone(), alloc::format!("{:?}", i.dtype)),
            )
        })
        .collect();
    let report = shape_report(&expected, &found);
    if !report.is_empty() {
        return Err(PolicyError::CheckpointMismatch {
            path: path.to_path_buf(),
            report,
        });
    }
    Ok(())
}

/// How many values of `t` are NaN or ±∞ (on the host; f32 tensors).
fn count_non_finite(t: &Tensor) -> Result<usize> {
    let v: Vec<f32> = t
        .flatten_all()?
        .to_dtype(candle_core::DType::F32)?
        .to_vec1()?;
    Ok(v.iter().filter(|x| !x.is_finite()).count())
}

/// Loads weights from `path` into `agent` after checking every name, shape and dtype, and
/// that every value is finite. Nothing is written into `agent` unless all checks pass.
///
/// # Errors
/// [`PolicyError::CheckpointMismatch`] listing every difference;
/// [`PolicyError::NonFiniteWeight`] naming the first tensor (by name) holding NaN or ±∞;
/// I/O errors.
pub fn load_weights(agent: &ActorCritic, path: &Path) -> Result<()> {
    // Read on the host: the finiteness check looks at every value there.
    let tensors = load_tensors(path, &Device::Cpu)?;
    let report = mismatch_report(agent, &tensors);
    if !report.is_empty() {
        return Err(PolicyError::CheckpointMismatch {
            path: path.to_path_buf(),
            report,
        });
    }
    let vars = agent.named_vars();
    for (name, _) in &vars {
        let t = &tensors[name];
        let count = count_non_finite(t)?;
        if count > 0 {
            return Err(PolicyError::NonFiniteWeight {
                path: path.to_path_buf(),
                tensor: name.clone(),
                count,
                total: t.elem_count(),
            });
        }
    }
    for (name, var) in vars {
        var.set(&tensors[&name].to_device(agent.device())?)?;
    }
    Ok(())
}

/// Loads a policy checkpoint from `dir` onto `device`: the entry point for evaluation and
/// deployment. In order: [`load_config`] (sizes validated), [`check_weights_header`]
/// (tensor names and shapes against the config, before building), the network built,
/// [`load_weights`] (again names and shapes, and every value finite).
///
/// # Errors
/// As [`load_config`], [`check_weights_header`] and [`load_weights`].
pub fn load_policy(dir: &Path, device: &Device) -> Result<(ActorCritic, CheckpointConfig)> {
    let cfg = load_config(dir)?;
    let weights = dir.join(MODEL_FILE);
    check_weights_header(&cfg.policy, &weights)?;
    let agent = ActorCritic::build(cfg.policy.clone(), device)?;
    load_weights(&agent, &weights)?;
    Ok((agent, cfg))
}

/// Restores a training checkpoint into `ppo` (whose network must match the checkpoint):
/// weights, optimiser moments, counters and rng. Returns the saved state.
///
/// # Errors
/// As [`load_weights`]; a missing or mismatched optimiser state.
pub fn load_training(dir: &Path, ppo: &mut Ppo) -> Result<TrainState> {
    load_weights(&ppo.agent, &dir.join(MODEL_FILE))?;
    let state: TrainState = read_json(&dir.join(STATE_FILE))?;
    let moments = load_tensors(&dir.join(OPTIMIZER_FILE), ppo.agent.device())?;
    let moments: Vec<(String, Tensor)> = moments.into_iter().collect();
    ppo.optimizer
        .load_state(&moments, state.optimizer_steps)
        .map_err(|e| PolicyError::Format {
            path: dir.join(OPTIMIZER_FILE),
            message: e.to_string(),
        })?;
    ppo.restore(state.rng, state.global_step, state.iteration);
    Ok(state)
}

/// The `latest/` and `best/` checkpoint directories of a run.
pub fn run_dirs(out: &Path) -> (PathBuf, PathBuf) {
    (out.join("latest"), out.join("best"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::obs::{Method, ObsBatch, ObsSpec};

    /// A fresh, empty temporary directory for one test.
    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(alloc::format!(
            "docir-policy-unit-{name}-{}",
            std::process::id()
        ));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    fn small_net() -> ActorCritic {
        let mut cfg = PolicyConfig::new(ObsSpec::new(Method::Docir, 32, 32, 3));
        cfg.hidden = alloc::vec![32, 32];
        ActorCritic::new(cfg, &Device::Cpu, 7).unwrap()
    }

    /// Sets `k` values of `name` to `bad` (bypassing every check, as a damaged file would).
    fn poison(agent: &ActorCritic, name: &str, k: usize, bad: f32) {
        let (_, var) = agent
            .named_vars()
            .into_iter()
            .find(|(n, _)| n == name)
            .unwrap();
        let mut v: Vec<f32> = var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        v[..k].iter_mut().for_each(|x| *x = bad);
        var.set(&Tensor::from_vec(v, var.dims(), &Device::Cpu).unwrap())
            .unwrap();
    }

    fn write_config(dir: &Path, edit: impl FnOnce(&mut serde_json::Value)) {
        let path = dir.join(CONFIG_FILE);
        let mut v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        edit(&mut v);
        std::fs::write(&path, serde_json::to_string(&v).unwrap()).unwrap();
    }

    #[test]
    fn non_finite_weights_fail_to_load_naming_the_tensor() {
        for (bad, tensor, k) in [
            (f32::NAN, "trunk.0.weight", 3),
            (f32::INFINITY, "actor_mean.bias", 1),
            (f32::NEG_INFINITY, "encoder.wrist.conv0.weight", 2),
        ] {
            let dir = tmp("nonfinite");
            let net = small_net();
            save_policy(&dir, &net, &EnvConfig::default()).unwrap();
            // The clean checkpoint loads.
            load_policy(&dir, &Device::Cpu).unwrap();
            poison(&net, tensor, k, bad);
            save_policy(&dir, &net, &EnvConfig::default()).unwrap();
            let err = load_policy(&dir, &Device::Cpu).unwrap_err();
            match &err {
                PolicyError::NonFiniteWeight {
                    tensor: t,
                    count,
                    path,
                    ..
                } => {
                    assert_eq!(t, tensor);
                    assert_eq!(*count, k);
                    assert!(path.ends_with(MODEL_FILE), "{path:?}");
                }
                other => panic!("expected NonFiniteWeight, got {other:?}"),
            }
            let msg = err.to_string();
            assert!(
                msg.contains(&alloc::format!(
                    "weight `{tensor}` has {k} non-finite values"
                )),
                "{msg}"
            );
            // load_weights into an existing network refuses too and leaves it untouched.
            let fresh = small_net();
            let before = fresh.named_vars()[0].1.as_tensor().flatten_all().unwrap();
            let err = load_weights(&fresh, &dir.join(MODEL_FILE)).unwrap_err();
            assert!(
                matches!(err, PolicyError::NonFiniteWeight { .. }),
                "{err:?}"
            );
            let after = fresh.named_vars()[0].1.as_tensor().flatten_all().unwrap();
            assert_eq!(
                before.to_vec1::<f32>().unwrap(),
                after.to_vec1::<f32>().unwrap()
            );
            let _ = std::fs::remove_dir_all(&dir);
        }
    }

    #[test]
    fn absurd_config_sizes_fail_quickly_with_config_errors() {
        let dir = tmp("absurd");
        save_policy(&dir, &small_net(), &EnvConfig::default()).unwrap();
        type Edit = fn(&mut serde_json::Value);
        let cases: [(&str, Edit); 4] = [
            ("hidden[0] = 1099511627776", |v| {
                v["policy"]["hidden"][0] = (1u64 << 40).into();
            }),
            ("obs.width = 1099511627776", |v| {
                v["policy"]["obs"]["width"] = (1u64 << 40).into();
                v["policy"]["encoder"]["width"] = (1u64 << 40).into();
            }),
            ("encoder.height = 1000000", |v| {
                v["policy"]["encoder"]["height"] = 1_000_000.into();
            }),
            ("encoder.out_dim = 1099511627776", |v| {
                v["policy"]["encoder"]["out_dim"] = (1u64 << 40).into();
            }),
        ];
        for (needle, edit) in cases {
            let saved = std::fs::read_to_string(dir.join(CONFIG_FILE)).unwrap();
            write_config(&dir, edit);
            let t = std::time::Instant::now();
            let err = load_policy(&dir, &Device::Cpu).unwrap_err();
            assert!(
                t.elapsed().as_secs() < 5,
                "{needle}: took {:?}",
                t.elapsed()
            );
            assert!(matches!(err, PolicyError::Config(_)), "{needle}: {err:?}");
            let msg = err.to_string();
            assert!(msg.contains(needle), "{msg}");
            assert!(msg.contains(CONFIG_FILE), "{msg}");
            let err = load_config(&dir).unwrap_err();
            assert!(matches!(err, PolicyError::Config(_)), "{needle}: {err:?}");
            std::fs::write(dir.join(CONFIG_FILE), saved).unwrap();
        }
        load_policy(&dir, &Device::Cpu).unwrap();
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn weights_header_is_compared_with_the_config_before_building() {
        let dir = tmp("header");
        save_policy(&dir, &small_net(), &EnvConfig::default()).unwrap();
        // A valid config for another network: every difference is named from the header.
        write_config(&dir, |v| v["policy"]["hidden"][1] = 16.into());
        let err = load_policy(&dir, &Device::Cpu).unwrap_err();
        assert!(
            matches!(err, PolicyError::CheckpointMismatch { .. }),
            "{err:?}"
        );
        let msg = err.to_string();
        assert!(
            msg.contains("trunk.1.weight: expected shape [16, 32], found [32, 32]"),
            "{msg}"
        );
        assert!(msg.contains("critic.weight"), "{msg}");
        // A truncated weights file is a format error, found from the header alone.
        write_config(&dir, |v| v["policy"]["hidden"][1] = 32.into());
        let path = dir.join(MODEL_FILE);
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 4]).unwrap();
        let err = load_policy(&dir, &Device::Cpu).unwrap_err();
        assert!(matches!(err, PolicyError::Format { .. }), "{err:?}");
        // A header claiming a huge size.
        let mut huge = bytes.clone();
        huge[..8].copy_from_slice(&(1u64 << 60).to_le_bytes());
        std::fs::write(&path, &huge).unwrap();
        let err = load_policy(&dir, &Device::Cpu).unwrap_err();
        assert!(matches!(err, PolicyError::Format { .. }), "{err:?}");
        std::fs::write(&path, &bytes).unwrap();
        load_policy(&dir, &Device::Cpu).unwrap();
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn committed_checkpoints_still_load_and_act() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../checkpoints");
        let mut loaded = 0;
        for name in ["docir-pick-varying-2c1p", "docir-pick-varying-3c2p"] {
            let dir = root.join(name);
            if !dir.join(MODEL_FILE).exists() {
                continue;
            }
            let (agent, cfg) = load_policy(&dir, &Device::Cpu).unwrap();
            let spec = &cfg.policy.obs;
            let x = ObsBatch::zeros(spec, 2)
                .to_tensors(spec, &Device::Cpu)
                .unwrap();
            assert_eq!(agent.act_deterministic(&x).unwrap().len(), 2);
            loaded += 1;
        }
        assert!(loaded > 0, "no committed checkpoint under {root:?}");
    }
}
