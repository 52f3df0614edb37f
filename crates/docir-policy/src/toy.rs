//! A tiny point-reach environment for tests and smoke runs: a 2-D "TCP" square moves over
//! a table towards the target among `objects` coloured squares, seen from above by both
//! cameras. It speaks `docir_sim`'s [`Env`] types (views with segmentation, an id map,
//! proprioception), so the whole observation pipeline runs unchanged, at a cost of
//! microseconds per step. The target is visible only in the images: learning it needs
//! the pixels.

use alloc::vec::Vec;

use docir_mask::IdMap;
use docir_sim::env::{Action, Env, EnvSnapshot, Observation, Proprio, Step, StepInfo, View};
use docir_sim::error::SimError;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Segmentation id of the TCP square.
const ROBOT_ID: u16 = 2;
/// Id of the first object (as in docir-sim).
const OBJECT_ID: u16 = 32;
const PALETTE: [[u8; 3]; 4] = [[200, 40, 40], [40, 170, 60], [40, 70, 210], [225, 200, 40]];

/// Settings of [`ReachEnv`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReachConfig {
    /// Image side (pixels).
    pub size: usize,
    /// Coloured squares (1–4); one is the target each episode.
    pub objects: usize,
    /// Episode length.
    pub max_steps: u32,
    /// TCP displacement per unit action (fraction of the table).
    pub max_step: f32,
    /// Success distance (fraction of the table).
    pub success_radius: f32,
}

impl Default for ReachConfig {
    fn default() -> Self {
        Self {
            size: 16,
            objects: 2,
            max_steps: 20,
            max_step: 0.12,
            success_radius: 0.1,
        }
    }
}

/// The environment. Privileged state: TCP xy, target xy, offset.
#[derive(Debug, Clone)]
pub struct ReachEnv {
    cfg: ReachConfig,
    tcp: [f32; 2],
    objects: Vec<[f32; 2]>,
    target: usize,
    steps: u32,
    prev: [f32; 4],
    live: bool,
}

impl ReachEnv {
    /// A new environment (call [`Env::reset`] first).
    pub fn new(cfg: ReachConfig) -> Self {
        Self {
            cfg,
            tcp: [0.5; 2],
            objects: Vec::new(),
            target: 0,
            steps: 0,
            prev: [0.0; 4],
            live: false,
        }
    }

    fn distance(&self) -> f32 {
        let t = self.objects[self.target];
        ((self.tcp[0] - t[0]).powi(2) + (self.tcp[1] - t[1]).powi(2)).sqrt()
    }

    fn view(&self) -> View {
        let s = self.cfg.size;
        let mut v = View {
            width: s,
            height: s,
            rgb: alloc::vec![150; s * s * 3],
            seg: alloc::vec![1; s * s],
        };
        let mut draw = |p: [f32; 2], id: u16, rgb: [u8; 3]| {
            let cx = (p[0] * (s - 1) as f32).round() as i64;
            let cy = (p[1] * (s - 1) as f32).round() as i64;
            for y in cy - 1..=cy + 1 {
                for x in cx - 1..=cx + 1 {
                    if (0..s as i64).contains(&x) && (0..s as i64).contains(&y) {
                        let i = y as usize * s + x as usize;
                        v.seg[i] = id;
                        v.rgb[3 * i..3 * i + 3].copy_from_slice(&rgb);
                    }
                }
            }
        };
        for (k, &o) in self.objects.iter().enumerate() {
            draw(o, OBJECT_ID + k as u16, PALETTE[k % PALETTE.len()]);
        }
        draw(self.tcp, ROBOT_ID, [240, 240, 240]);
        v
    }

    fn observe(&self) -> Observation {
        let mut map = IdMap::new();
        // Ids are fixed and few: these pushes cannot fail.
        let _ = map.add(0, docir_mask::IdClass::Background);
        let _ = map.add(1, docir_mask::IdClass::Table);
        let _ = map.add(ROBOT_ID, docir_mask::IdClass::Robot);
        for k in 0..self.objects.len() {
            let _ = map.add_object(OBJECT_ID + k as u16);
        }
        let t = self.objects[self.target];
        let view = self.view();
        Observation {
            base: view.clone(),
            wrist: view,
            proprio: Proprio {
                ee_pos: [self.tcp[0], self.tcp[1], 0.0],
                ee_quat: [1.0, 0.0, 0.0, 0.0],
                prev_action: self.prev,
                ..Proprio::default()
            },
            target: self.target,
            interest: alloc::vec![self.target],
            id_map: map,
            state: Some(alloc::vec![
                self.tcp[0],
                self.tcp[1],
                t[0],
                t[1],
                t[0] - self.tcp[0],
                t[1] - self.tcp[1]
            ]),
        }
    }

    /// Length of the privileged state.
    pub const STATE_DIM: usize = 6;
}

/// What [`ReachEnv`]'s [`Env::snapshot`] keeps: everything but the config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct ReachSnapshot {
    tcp: [f32; 2],
    objects: Vec<[f32; 2]>,
    target: usize,
    steps: u32,
    prev: [f32; 4],
    live: bool,
}

impl Env for ReachEnv {
    fn reset(&mut self, seed: u64) -> Result<Observation, SimError> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let n = self.cfg.objects.clamp(1, PALETTE.len());
        self.objects.clear();
        while self.objects.len() < n {
            let p = [rng.random_range(0.1..0.9), rng.random_range(0.1..0.9)];
            let far = self
                .objects
                .iter()
                .all(|o: &[f32; 2]| (o[0] - p[0]).abs().max((o[1] - p[1]).abs()) > 0.25);
            if far {
                self.objects.push(p);
            }
        }
        self.target = rng.random_range(0..n);
        self.tcp = [rng.random_range(0.1..0.9), rng.random_range(0.1..0.9)];
        self.steps = 0;
        self.prev = [0.0; 4];
        self.live = true;
        Ok(self.observe())
    }

    fn step(&mut self, action: &Action) -> Result<Step, SimError> {
        if !self.live {
            return Err(SimError::NeedsReset);
        }
        let a = action.sanitised()?;
        for i in 0..2 {
            self.tcp[i] = (self.tcp[i] + a.delta[i] * self.cfg.max_step).clamp(0.0, 1.0);
        }
        self.prev = a.to_array();
        self.steps += 1;
        let d = self.distance();
        let success = d < self.cfg.success_radius;
        let truncated = !success && self.steps >= self.cfg.max_steps;
        self.live = !(success || truncated);
        Ok(Step {
            obs: self.observe(),
            reward: 1.0 - (3.0 * d).tanh(),
            terminated: success,
            truncated,
            info: StepInfo {
                success,
                elapsed_steps: self.steps,
                tcp_to_target: d,
                ..StepInfo::default()
            },
            final_obs: None,
        })
    }

    fn snapshot(&self) -> Option<EnvSnapshot> {
        EnvSnapshot::of(&ReachSnapshot {
            tcp: self.tcp,
            objects: self.objects.clone(),
            target: self.target,
            steps: self.steps,
            prev: self.prev,
            live: self.live,
        })
        .ok()
    }

    fn restore(&mut self, snapshot: &EnvSnapshot) -> Result<Observation, SimError> {
        let s: ReachSnapshot = snapshot.read()?;
        if s.objects.len() != self.cfg.objects.clamp(1, PALETTE.len())
            || s.target >= s.objects.len()
        {
            return Err(SimError::Snapshot(alloc::format!(
                "{} objects (target {}), but the config has {}",
                s.objects.len(),
                s.target,
                self.cfg.objects
            )));
        }
        self.tcp = s.tcp;
        self.objects = s.objects;
        self.target = s.target;
        self.steps = s.steps;
        self.prev = s.prev;
        self.live = s.live;
        Ok(self.observe())
    }
}
