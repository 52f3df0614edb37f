//! `docir._native`: the Rust half of the `docir` Python package (python/).
//!
//! The Gymnasium classes, spaces and registration live in Python (python/docir); this module
//! gives them a single simulator ([`Sim`]), a batch stepped in Rust threads with the GIL
//! released ([`VecSim`]), docir-mask's groupings as a function on numpy arrays ([`mask`]) and
//! an animated GIF writer ([`write_gif`]). Every error a user can cause arrives in Python as a
//! `ValueError` (bad config, action, array or argument) or `RuntimeError` (stepping an ended
//! episode, a file that cannot be written) carrying the Rust error's message; nothing here
//! panics on user input.

use docir_mask::{Disentangler, Grouping, IdMap, MaskOptions, SegId};
use docir_sim::api::{Action, Env, Observation, Step};
use docir_sim::video::{hstack, write_gif as write_gif_file, RgbFrame, VideoError};
use docir_sim::{EnvConfig, SimEnv, SimError};
use numpy::{PyArray1, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use rayon::prelude::*;

fn sim_err(e: SimError) -> PyErr {
    match e {
        SimError::NeedsReset | SimError::Io { .. } => PyRuntimeError::new_err(e.to_string()),
        other => PyValueError::new_err(other.to_string()),
    }
}

fn value_err(msg: impl Into<String>) -> PyErr {
    PyValueError::new_err(msg.into())
}

/// Parses a config given as JSON (what Python's `json.dumps` of the TOML's dict gives):
/// missing keys take their defaults, unknown keys are refused, then the config is validated.
fn parse_config(json: &str) -> PyResult<EnvConfig> {
    let cfg: EnvConfig =
        serde_json::from_str(json).map_err(|e| value_err(format!("invalid config: {e}")))?;
    cfg.validate().map_err(sim_err)?;
    Ok(cfg)
}

fn config_json(cfg: &EnvConfig) -> PyResult<String> {
    serde_json::to_string(cfg).map_err(|e| value_err(format!("config: {e}")))
}

fn action_from(values: &[f32]) -> PyResult<Action> {
    let a: [f32; 4] = values.try_into().map_err(|_| {
        value_err(format!(
            "an action has 4 components [dx, dy, dz, gripper], got {}",
            values.len()
        ))
    })?;
    Ok(Action::from_array(a))
}

fn id_map_dict<'py>(py: Python<'py>, map: &IdMap) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("background", map.background().to_vec())?;
    d.set_item("table", map.table().to_vec())?;
    d.set_item("robot", map.robot().to_vec())?;
    d.set_item("objects", map.objects().to_vec())?;
    Ok(d)
}

fn id_map_from(d: &Bound<'_, PyDict>) -> PyResult<IdMap> {
    fn ids(d: &Bound<'_, PyDict>, key: &str) -> PyResult<Vec<SegId>> {
        match d.get_item(key)? {
            Some(v) => v
                .extract::<Vec<SegId>>()
                .map_err(|_| value_err(format!("id_map[{key:?}] must be a list of ids 0..=65535"))),
            None => Ok(Vec::new()),
        }
    }
    for (key, _) in d.iter() {
        let key: String = key.extract()?;
        if !matches!(key.as_str(), "background" | "table" | "robot" | "objects") {
            return Err(value_err(format!(
                "unknown id_map key {key:?} (expected background, table, robot, objects)"
            )));
        }
    }
    IdMap::from_parts(
        &ids(d, "background")?,
        &ids(d, "table")?,
        &ids(d, "robot")?,
        &ids(d, "objects")?,
    )
    .map_err(|e| value_err(format!("id_map: {e}")))
}

/// One observation as the dict the Python env returns, arrays copied into numpy.
fn obs_dict<'py>(py: Python<'py>, obs: &Observation) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    if !obs.base.rgb.is_empty() {
        for (name, v) in [("base", &obs.base), ("wrist", &obs.wrist)] {
            let rgb = PyArray1::from_slice(py, &v.rgb).reshape([v.height, v.width, 3])?;
            let seg = PyArray1::from_slice(py, &v.seg).reshape([v.height, v.width])?;
            d.set_item(format!("{name}_rgb"), rgb)?;
            d.set_item(format!("{name}_seg"), seg)?;
        }
    }
    d.set_item("proprio", PyArray1::from_vec(py, obs.proprio.to_vec()))?;
    d.set_item(
        "state",
        PyArray1::from_slice(py, obs.state.as_deref().unwrap_or_default()),
    )?;
    d.set_item("target", obs.target)?;
    Ok(d)
}

fn step_info<'py>(py: Python<'py>, s: &Step) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    let i = &s.info;
    d.set_item("success", i.success)?;
    d.set_item("grasped", i.grasped)?;
    d.set_item("displaced", i.displaced)?;
    d.set_item("elapsed_steps", i.elapsed_steps)?;
    d.set_item("max_displacement", i.max_displacement)?;
    d.set_item("tcp_to_target", i.tcp_to_target)?;
    d.set_item("ik_limited", i.ik_limited)?;
    d.set_item("interest", s.obs.interest.clone())?;
    Ok(d)
}

/// Both views side by side, `(height, 2 * width, 3)`; black where rendering is off.
fn side_by_side(obs: &Observation, width: usize, height: usize) -> Vec<u8> {
    // The config's size, not the views' own: a view without pixels stays a black tile.
    let tiles = [&obs.base, &obs.wrist].map(|v| RgbFrame {
        width,
        height,
        rgb: &v.rgb,
    });
    hstack(&tiles, 0).2
}

fn copy_if_sized<T: Copy>(dst: &mut [T], src: &[T]) {
    if dst.len() == src.len() {
        dst.copy_from_slice(src);
    }
}

/// One simulator: `docir.DocirEnv`'s engine.
#[pyclass(module = "docir._native")]
struct Sim {
    env: SimEnv,
    last: Option<Observation>,
}

#[pymethods]
impl Sim {
    /// Builds a simulator from a config as JSON.
    #[new]
    fn new(config_json: &str) -> PyResult<Self> {
        let cfg = parse_config(config_json)?;
        Ok(Self {
            env: SimEnv::new(cfg).map_err(sim_err)?,
            last: None,
        })
    }

    /// Starts the episode of `seed` (the same as the Rust `Env::reset(seed)`); returns the
    /// observation dict and the info dict.
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        seed: u64,
    ) -> PyResult<(Bound<'py, PyDict>, Bound<'py, PyDict>)> {
        let env = &mut self.env;
        let obs = py.detach(|| env.reset(seed)).map_err(sim_err)?;
        let d = obs_dict(py, &obs)?;
        let info = PyDict::new(py);
        info.set_item("interest", obs.interest.clone())?;
        info.set_item("episode_seed", seed)?;
        self.last = Some(obs);
        Ok((d, info))
    }

    /// One step: `(obs, reward, terminated, truncated, info)`.
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        action: Vec<f32>,
    ) -> PyResult<(Bound<'py, PyDict>, f32, bool, bool, Bound<'py, PyDict>)> {
        let a = action_from(&action)?;
        let env = &mut self.env;
        let s = py.detach(|| env.step(&a)).map_err(sim_err)?;
        let d = obs_dict(py, &s.obs)?;
        let info = step_info(py, &s)?;
        let out = (d, s.reward, s.terminated, s.truncated, info);
        self.last = Some(s.obs);
        Ok(out)
    }

    /// The last observation's two views side by side as `(height, 2 * width, 3)` `uint8`.
    fn render<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let cfg = self.env.config();
        let (w, h) = (cfg.width, cfg.height);
        let rgb = match &self.last {
            Some(obs) => side_by_side(obs, w, h),
            None => vec![0; h * 2 * w * 3],
        };
        Ok(PyArray1::from_vec(py, rgb)
            .reshape([h, 2 * w, 3])?
            .into_any())
    }

    /// The segmentation ids of background, table, robot links and objects (object index order).
    fn id_map<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        id_map_dict(py, self.env.id_map())
    }

    /// The validated config, as JSON with every default filled in.
    fn config_json(&self) -> PyResult<String> {
        config_json(self.env.config())
    }

    /// Length of the privileged state vector.
    #[getter]
    fn state_dim(&self) -> usize {
        self.env.config().state_dim()
    }
}

/// How a [`VecSim`] starts the next episode of an environment whose episode ended.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Autoreset {
    /// Gymnasium 1.x's default: the step after the end resets (its action is ignored) and
    /// returns the new episode's first observation with reward 0.
    NextStep,
    /// The ending step resets at once; its last observation goes to `final_obs`.
    SameStep,
}

/// What one environment of a batch did in one call.
struct Slot {
    obs: Observation,
    reward: f32,
    terminated: bool,
    truncated: bool,
    info: docir_sim::api::StepInfo,
    final_obs: Option<Observation>,
}

/// `n` simulators stepped on a rayon pool with the GIL released: `docir.DocirVectorEnv`'s
/// engine. Episode `k` of env `i` has the seed `base_seed + k * n + i`, as the Rust
/// `VecEnv` (and so the Rust trainer) numbers them.
#[pyclass(module = "docir._native")]
struct VecSim {
    envs: Vec<SimEnv>,
    pool: rayon::ThreadPool,
    base_seed: u64,
    episodes: Vec<u64>,
    pending: Vec<bool>,
    mode: Autoreset,
    started: bool,
    last: Vec<Observation>,
}

impl VecSim {
    fn seed(&self, i: usize, k: u64) -> u64 {
        self.base_seed
            .wrapping_add(k.wrapping_mul(self.envs.len() as u64))
            .wrapping_add(i as u64)
    }

    /// The batch as numpy arrays with a leading env axis: the views are gathered on the
    /// pool with the GIL released, then moved into numpy without another copy.
    fn batch<'py>(&self, py: Python<'py>, slots: &[Slot]) -> PyResult<Bound<'py, PyDict>> {
        let n = slots.len();
        let d = PyDict::new(py);
        let cfg = self.envs[0].config();
        let (w, h, hw) = (cfg.width, cfg.height, cfg.width * cfg.height);
        if cfg.render {
            let mut base_rgb = vec![0u8; n * hw * 3];
            let mut base_seg = vec![0u16; n * hw];
            let mut wrist_rgb = vec![0u8; n * hw * 3];
            let mut wrist_seg = vec![0u16; n * hw];
            let pool = &self.pool;
            py.detach(|| {
                pool.install(|| {
                    slots
                        .par_iter()
                        .zip(base_rgb.par_chunks_mut(hw * 3))
                        .zip(base_seg.par_chunks_mut(hw))
                        .zip(wrist_rgb.par_chunks_mut(hw * 3))
                        .zip(wrist_seg.par_chunks_mut(hw))
                        .for_each(|((((s, br), bs), wr), ws)| {
                            copy_if_sized(br, &s.obs.base.rgb);
                            copy_if_sized(bs, &s.obs.base.seg);
                            copy_if_sized(wr, &s.obs.wrist.rgb);
                            copy_if_sized(ws, &s.obs.wrist.seg);
                        })
                })
            });
            let rgb = |v: Vec<u8>| PyArray1::from_vec(py, v).reshape([n, h, w, 3]);
            let seg = |v: Vec<u16>| PyArray1::from_vec(py, v).reshape([n, h, w]);
            d.set_item("base_rgb", rgb(base_rgb)?)?;
            d.set_item("base_seg", seg(base_seg)?)?;
            d.set_item("wrist_rgb", rgb(wrist_rgb)?)?;
            d.set_item("wrist_seg", seg(wrist_seg)?)?;
        }
        let pd = docir_sim::api::Proprio::DIM;
        let mut proprio = vec![0f32; n * pd];
        for (s, out) in slots.iter().zip(proprio.chunks_mut(pd)) {
            s.obs.proprio.write_to(out);
        }
        d.set_item("proprio", PyArray1::from_vec(py, proprio).reshape([n, pd])?)?;
        let sd = cfg.state_dim();
        // A simulator always measures the state; zeros keep the batch rectangular otherwise.
        let mut state = vec![0f32; n * sd];
        for (s, out) in slots.iter().zip(state.chunks_mut(sd.max(1))) {
            if let Some(v) = s.obs.state.as_deref() {
                copy_if_sized(out, v);
            }
        }
        d.set_item("state", PyArray1::from_vec(py, state).reshape([n, sd])?)?;
        let target: Vec<i64> = slots.iter().map(|s| s.obs.target as i64).collect();
        d.set_item("target", PyArray1::from_vec(py, target))?;
        Ok(d)
    }

    fn infos<'py>(&self, py: Python<'py>, slots: &[Slot]) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        let col_b = |f: fn(&Slot) -> bool| slots.iter().map(f).collect::<Vec<bool>>();
        let col_f = |f: fn(&Slot) -> f32| slots.iter().map(f).collect::<Vec<f32>>();
        d.set_item("success", PyArray1::from_vec(py, col_b(|s| s.info.success)))?;
        d.set_item("grasped", PyArray1::from_vec(py, col_b(|s| s.info.grasped)))?;
        d.set_item(
            "displaced",
            PyArray1::from_vec(py, col_b(|s| s.info.displaced)),
        )?;
        d.set_item(
            "ik_limited",
            PyArray1::from_vec(py, col_b(|s| s.info.ik_limited)),
        )?;
        d.set_item(
            "max_displacement",
            PyArray1::from_vec(py, col_f(|s| s.info.max_displacement)),
        )?;
        d.set_item(
            "tcp_to_target",
            PyArray1::from_vec(py, col_f(|s| s.info.tcp_to_target)),
        )?;
        let elapsed: Vec<i64> = slots
            .iter()
            .map(|s| i64::from(s.info.elapsed_steps))
            .collect();
        d.set_item("elapsed_steps", PyArray1::from_vec(py, elapsed))?;
        let seeds: Vec<u64> = (0..slots.len())
            .map(|i| self.seed(i, self.episodes[i]))
            .collect();
        d.set_item("episode_seed", PyArray1::from_vec(py, seeds))?;
        // Every env of a batch runs the same task, so the same number of objects of interest.
        let k = slots.first().map_or(0, |s| s.obs.interest.len());
        let mut interest = vec![-1i64; slots.len() * k];
        for (s, row) in slots.iter().zip(interest.chunks_mut(k.max(1))) {
            for (dst, &src) in row.iter_mut().zip(&s.obs.interest) {
                *dst = src as i64;
            }
        }
        d.set_item(
            "interest",
            PyArray1::from_vec(py, interest).reshape([slots.len(), k])?,
        )?;
        let finals = PyList::empty(py);
        for (i, s) in slots.iter().enumerate() {
            if let Some(f) = &s.final_obs {
                finals.append((i, obs_dict(py, f)?, f.interest.clone()))?;
            }
        }
        d.set_item("final_obs", finals)?;
        Ok(d)
    }
}

#[pymethods]
impl VecSim {
    /// `num_envs` simulators of one config (JSON), stepped on `threads` threads; `autoreset`
    /// is `"next_step"` (Gymnasium's default) or `"same_step"`.
    #[new]
    #[pyo3(signature = (config_json, num_envs, threads, autoreset = "next_step"))]
    fn new(config_json: &str, num_envs: usize, threads: usize, autoreset: &str) -> PyResult<Self> {
        let cfg = parse_config(config_json)?;
        if num_envs == 0 {
            return Err(value_err("num_envs must be at least 1"));
        }
        let mode = match autoreset {
            "next_step" => Autoreset::NextStep,
            "same_step" => Autoreset::SameStep,
            other => {
                return Err(value_err(format!(
                    "autoreset {other:?}: expected \"next_step\" or \"same_step\""
                )))
            }
        };
        let envs = (0..num_envs)
            .map(|_| SimEnv::new(cfg.clone()))
            .collect::<Result<Vec<_>, _>>()
            .map_err(sim_err)?;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads.max(1))
            .build()
            .map_err(|e| PyRuntimeError::new_err(format!("thread pool: {e}")))?;
        Ok(Self {
            envs,
            pool,
            base_seed: 0,
            episodes: vec![0; num_envs],
            pending: vec![false; num_envs],
            mode,
            started: false,
            last: Vec::new(),
        })
    }

    /// Number of environments.
    #[getter]
    fn num_envs(&self) -> usize {
        self.envs.len()
    }

    /// Starts episode 0 of every env under `base_seed`; returns the batched obs and infos.
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        base_seed: u64,
    ) -> PyResult<(Bound<'py, PyDict>, Bound<'py, PyDict>)> {
        self.base_seed = base_seed;
        self.episodes.iter_mut().for_each(|k| *k = 0);
        self.pending.iter_mut().for_each(|p| *p = false);
        let seeds: Vec<u64> = (0..self.envs.len()).map(|i| self.seed(i, 0)).collect();
        let (envs, pool) = (&mut self.envs, &self.pool);
        let obs: Vec<Observation> = py
            .detach(|| {
                pool.install(|| {
                    envs.par_iter_mut()
                        .zip(seeds)
                        .map(|(e, s)| e.reset(s))
                        .collect::<Result<Vec<_>, _>>()
                })
            })
            .map_err(sim_err)?;
        let slots: Vec<Slot> = obs
            .into_iter()
            .map(|obs| Slot {
                obs,
                reward: 0.0,
                terminated: false,
                truncated: false,
                info: Default::default(),
                final_obs: None,
            })
            .collect();
        self.started = true;
        let out = (self.batch(py, &slots)?, self.infos(py, &slots)?);
        self.last = slots.into_iter().map(|s| s.obs).collect();
        Ok(out)
    }

    /// Steps every env with its row of `actions` (`(num_envs, 4)` float32):
    /// `(obs, rewards, terminations, truncations, infos)`.
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: PyReadonlyArrayDyn<'py, f32>,
    ) -> PyResult<(
        Bound<'py, PyDict>,
        Bound<'py, PyAny>,
        Bound<'py, PyAny>,
        Bound<'py, PyAny>,
        Bound<'py, PyDict>,
    )> {
        if !self.started {
            return Err(PyRuntimeError::new_err(
                "step called before reset; call reset first",
            ));
        }
        let n = self.envs.len();
        if actions.shape() != [n, 4] {
            return Err(value_err(format!(
                "actions must have shape ({n}, 4), got {:?}",
                actions.shape()
            )));
        }
        let flat = actions
            .as_slice()
            .map_err(|_| value_err("actions must be a C-contiguous array"))?;
        let acts: Vec<Action> = flat
            .chunks_exact(4)
            .map(|c| Action::from_array([c[0], c[1], c[2], c[3]]))
            .collect();
        // Refuse the whole batch before any env moves.
        for a in &acts {
            a.sanitised().map_err(sim_err)?;
        }
        let seeds_next: Vec<u64> = (0..n).map(|i| self.seed(i, self.episodes[i] + 1)).collect();
        let mode = self.mode;
        let (envs, pool, pending) = (&mut self.envs, &self.pool, &self.pending);
        let slots: Vec<Slot> = py
            .detach(|| {
                pool.install(|| {
                    envs.par_iter_mut()
                        .zip(acts.par_iter())
                        .zip(seeds_next.par_iter())
                        .zip(pending.par_iter())
                        .map(|(((env, a), &seed), &pending)| -> Result<Slot, SimError> {
                            if pending {
                                return Ok(Slot {
                                    obs: env.reset(seed)?,
                                    reward: 0.0,
                                    terminated: false,
                                    truncated: false,
                                    info: Default::default(),
                                    final_obs: None,
                                });
                            }
                            let s = env.step(a)?;
                            let ended = s.terminated || s.truncated;
                            let (obs, final_obs) = if ended && mode == Autoreset::SameStep {
                                (env.reset(seed)?, Some(s.obs))
                            } else {
                                (s.obs, None)
                            };
                            Ok(Slot {
                                obs,
                                reward: s.reward,
                                terminated: s.terminated,
                                truncated: s.truncated,
                                info: s.info,
                                final_obs,
                            })
                        })
                        .collect::<Result<Vec<_>, _>>()
                })
            })
            .map_err(sim_err)?;
        for (i, s) in slots.iter().enumerate() {
            let ended = s.terminated || s.truncated;
            match mode {
                Autoreset::NextStep => {
                    if self.pending[i] {
                        self.episodes[i] += 1;
                    }
                    self.pending[i] = ended;
                }
                Autoreset::SameStep => {
                    if ended {
                        self.episodes[i] += 1;
                    }
                }
            }
        }
        let obs = self.batch(py, &slots)?;
        let rewards: Vec<f32> = slots.iter().map(|s| s.reward).collect();
        let term: Vec<bool> = slots.iter().map(|s| s.terminated).collect();
        let trunc: Vec<bool> = slots.iter().map(|s| s.truncated).collect();
        let infos = self.infos(py, &slots)?;
        self.last = slots.into_iter().map(|s| s.obs).collect();
        Ok((
            obs,
            PyArray1::from_vec(py, rewards).into_any(),
            PyArray1::from_vec(py, term).into_any(),
            PyArray1::from_vec(py, trunc).into_any(),
            infos,
        ))
    }

    /// Env `index`'s last observation, both views side by side.
    fn render<'py>(&self, py: Python<'py>, index: usize) -> PyResult<Bound<'py, PyAny>> {
        let cfg = self.envs[0].config();
        let (w, h) = (cfg.width, cfg.height);
        let rgb = match self.last.get(index) {
            Some(obs) => side_by_side(obs, w, h),
            None if index < self.envs.len() => vec![0; h * 2 * w * 3],
            None => {
                return Err(value_err(format!(
                    "env index {index} out of range for {} envs",
                    self.envs.len()
                )))
            }
        };
        Ok(PyArray1::from_vec(py, rgb)
            .reshape([h, 2 * w, 3])?
            .into_any())
    }

    /// The id map every env shares.
    fn id_map<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        id_map_dict(py, self.envs[0].id_map())
    }

    /// The validated config as JSON.
    fn config_json(&self) -> PyResult<String> {
        config_json(self.envs[0].config())
    }

    /// Length of the privileged state vector.
    #[getter]
    fn state_dim(&self) -> usize {
        self.envs[0].config().state_dim()
    }
}

fn grouping_from(name: &str, slots: Option<usize>) -> PyResult<Grouping> {
    Ok(match name {
        "docir" => Grouping::Docir,
        "ablation-a" | "a" => Grouping::AblationA,
        "ablation-b" | "b" => Grouping::AblationB,
        "ablation-c" | "c" => Grouping::AblationC,
        "flat" => Grouping::Flat,
        "ocr" => Grouping::Ocr {
            slots: slots.ok_or_else(|| value_err("grouping \"ocr\" needs slots"))?,
        },
        other => {
            return Err(value_err(format!(
                "unknown grouping {other:?} (docir, ablation-a, ablation-b, ablation-c, ocr, flat)"
            )))
        }
    })
}

/// docir-mask's groupings of one view or a batch of views: `rgb` `(..., H, W, 3)` uint8 and
/// `seg` `(..., H, W)` uint16 give `(..., groups, channels, H, W)`, float32 in [0, 1] or
/// uint8 (`dtype="uint8"`, mask 0/255). `interest` is the objects of interest as object
/// indices (one list, or one list per batch row).
#[pyfunction]
#[pyo3(signature = (rgb, seg, id_map, interest, grouping = "docir", slots = None, dtype = "float32"))]
#[allow(clippy::too_many_arguments)]
fn mask<'py>(
    py: Python<'py>,
    rgb: PyReadonlyArrayDyn<'py, u8>,
    seg: PyReadonlyArrayDyn<'py, u16>,
    id_map: &Bound<'py, PyDict>,
    interest: &Bound<'py, PyAny>,
    grouping: &str,
    slots: Option<usize>,
    dtype: &str,
) -> PyResult<Bound<'py, PyAny>> {
    let grouping = grouping_from(grouping, slots)?;
    let map = id_map_from(id_map)?;
    let rs = rgb.shape().to_vec();
    let ss = seg.shape().to_vec();
    if rs.len() < 3
        || rs[rs.len() - 1] != 3
        || ss.len() + 1 != rs.len()
        || rs[..rs.len() - 1] != ss[..]
    {
        return Err(value_err(format!(
            "rgb must be (..., H, W, 3) and seg (..., H, W) with the same leading shape; got {rs:?} and {ss:?}"
        )));
    }
    let (h, w) = (ss[ss.len() - 2], ss[ss.len() - 1]);
    if h == 0 || w == 0 {
        return Err(value_err(format!("images must not be empty, got {h}x{w}")));
    }
    let lead = &ss[..ss.len() - 2];
    let batch: usize = lead.iter().product();
    let interests: Vec<Vec<usize>> = if let Ok(one) = interest.extract::<Vec<usize>>() {
        vec![one; batch]
    } else if let Ok(many) = interest.extract::<Vec<Vec<usize>>>() {
        if many.len() != batch {
            return Err(value_err(format!(
                "interest has {} rows for a batch of {batch}",
                many.len()
            )));
        }
        many
    } else {
        return Err(value_err(
            "interest must be a list of object indices or one such list per batch row",
        ));
    };
    let rgb = rgb
        .as_slice()
        .map_err(|_| value_err("rgb must be C-contiguous"))?;
    let seg = seg
        .as_slice()
        .map_err(|_| value_err("seg must be C-contiguous"))?;
    let per = grouping.output_len(w, h);
    let mut shape = lead.to_vec();
    shape.extend([grouping.num_groups(), grouping.channels_per_group(), h, w]);
    let kernels = interests
        .iter()
        .map(|i| {
            Disentangler::new(&map, grouping, i, MaskOptions::default())
                .map_err(|e| value_err(e.to_string()))
        })
        .collect::<PyResult<Vec<_>>>()?;
    // Row b of the batch through its own kernel, into its slice of one output buffer.
    fn run<T: Copy + Default>(
        kernels: &[Disentangler],
        (rgb, seg): (&[u8], &[u16]),
        (h, w, per): (usize, usize, usize),
        apply: impl Fn(
            &Disentangler,
            &[u8],
            &[u16],
            usize,
            usize,
            &mut [T],
        ) -> Result<(), docir_mask::MaskError>,
    ) -> PyResult<Vec<T>> {
        let mut out = vec![T::default(); kernels.len() * per];
        for (b, (k, o)) in kernels.iter().zip(out.chunks_mut(per)).enumerate() {
            let (px, rgb_px) = (h * w, h * w * 3);
            apply(
                k,
                &rgb[b * rgb_px..(b + 1) * rgb_px],
                &seg[b * px..(b + 1) * px],
                w,
                h,
                o,
            )
            .map_err(|e| value_err(e.to_string()))?;
        }
        Ok(out)
    }
    match dtype {
        "float32" => {
            let out = run(&kernels, (rgb, seg), (h, w, per), Disentangler::apply_f32)?;
            Ok(PyArray1::from_vec(py, out).reshape(shape)?.into_any())
        }
        "uint8" => {
            let out = run(&kernels, (rgb, seg), (h, w, per), Disentangler::apply_u8)?;
            Ok(PyArray1::from_vec(py, out).reshape(shape)?.into_any())
        }
        other => Err(value_err(format!(
            "dtype {other:?}: expected \"float32\" or \"uint8\""
        ))),
    }
}

/// Writes `frames` (a list of `(H, W, 3)` uint8 arrays, all the same size) as an animated GIF
/// at `fps` frames per second, looping.
#[pyfunction]
#[pyo3(signature = (path, frames, fps = 10.0))]
fn write_gif(path: &str, frames: Vec<PyReadonlyArrayDyn<'_, u8>>, fps: f64) -> PyResult<()> {
    let mut images = Vec::with_capacity(frames.len());
    for (i, f) in frames.iter().enumerate() {
        let s = f.shape();
        if s.len() != 3 || s[2] != 3 {
            return Err(value_err(format!("frame {i} must be (H, W, 3), got {s:?}")));
        }
        let data = f
            .as_slice()
            .map_err(|_| value_err(format!("frame {i} must be C-contiguous")))?;
        images.push(RgbFrame {
            width: s[1],
            height: s[0],
            rgb: data,
        });
    }
    write_gif_file(std::path::Path::new(path), &images, fps).map_err(|e| match e {
        VideoError::Io { .. } => PyRuntimeError::new_err(e.to_string()),
        _ => value_err(e.to_string()),
    })
}

/// The extension module.
#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Sim>()?;
    m.add_class::<VecSim>()?;
    m.add_function(wrap_pyfunction!(mask, m)?)?;
    m.add_function(wrap_pyfunction!(write_gif, m)?)?;
    m.add("MAX_SEG_ID", docir_mask::MAX_SEG_ID)?;
    m.add("PROPRIO_DIM", docir_sim::api::Proprio::DIM)?;
    Ok(())
}
