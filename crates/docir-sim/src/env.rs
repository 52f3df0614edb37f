//! The Gymnasium-style environment: observations, actions, steps and [`SimEnv`].

use docir_mask::{IdClass, IdMap};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use parry3d::shape::SharedShape;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::config::{EnvConfig, TargetMode, TaskKind};
use crate::contact::{self, Grasp, ObjectShape, Pusher};
use crate::error::SimError;
use crate::expert::Expert;
use crate::gripper::GripperModel;
use crate::kinematics::{IkParams, PandaKinematics};
use crate::scene::{
    self, FingerCorridor, Object, Support, BACKGROUND_ID, OBJECT_ID_BASE, ROBOT_IDS, TABLE_ID,
};
use crate::setup::RobotSetup;
use crate::state_bank::{self, PickEpisodes, StateBank};
use crate::task::{self, TaskTargets};

mod views;

pub use crate::api::{Action, Env, EnvSnapshot, Observation, Proprio, Step, StepInfo, View};
pub use crate::state::{GroundTruth, SimState};

/// Per-episode rendering parameters (domain randomisation lives here).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub(crate) struct EpisodeLook {
    pub light_dir: [f64; 3],
    pub light_intensity: f64,
    pub ambient: f64,
    pub base_eye: [f64; 3],
    pub base_look_at: [f64; 3],
    pub pixel_noise: f64,
}

impl EpisodeLook {
    /// The look before any domain randomisation: the configured base camera, fixed light.
    fn nominal(cfg: &EnvConfig) -> Self {
        EpisodeLook {
            light_dir: [0.3, 0.2, -1.0],
            light_intensity: 0.6,
            ambient: 0.45,
            base_eye: cfg.cameras.base.eye,
            base_look_at: cfg.cameras.base.look_at,
            pixel_noise: 0.0,
        }
    }
}

/// The single tabletop environment.
pub struct SimEnv {
    cfg: EnvConfig,
    kin: PandaKinematics,
    gripper: GripperModel,
    ik: IkParams,
    dt: f64,
    tcp_rot: UnitQuaternion<f64>,
    home_q: [f64; 7],
    corridor: FingerCorridor,
    tcp_min: [f64; 3],
    tcp_max: [f64; 3],
    pad_shape: SharedShape,
    palm_shape: SharedShape,
    link_shapes: Vec<(usize, SharedShape, Isometry3<f64>)>,
    state: SimState,
    shapes: Vec<ObjectShape>,
    id_map: IdMap,
    bank: Option<StateBank>,
    needs_reset: bool,
    render: bool,
    look: EpisodeLook,
    noise_rng: ChaCha8Rng,
    /// `noise_rng` before the last observation: a restored snapshot renders that again.
    obs_rng: ChaCha8Rng,
    views: views::Views,
    state_buf: Vec<f32>,
}

impl core::fmt::Debug for SimEnv {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("SimEnv")
            .field("cfg", &self.cfg)
            .field("state", &self.state)
            .finish_non_exhaustive()
    }
}

const DT: f64 = 0.05;

impl SimEnv {
    /// Builds an environment (validates the config, solves the home posture, loads the Place
    /// state bank if configured).
    ///
    /// # Errors
    /// As [`EnvConfig::validate`]; [`SimError::Config`] if `robot.home_tcp` is unreachable or
    /// no layout can be placed; state bank errors.
    pub fn new(cfg: EnvConfig) -> Result<Self, SimError> {
        // The home posture, TCP workspace and gripper, as the hardware path sees them too.
        let setup = RobotSetup::new(&cfg)?;
        let kin = PandaKinematics::panda();
        let (gripper, tcp_rot, tcp_min, tcp_max) =
            (setup.gripper, setup.tcp_rot, setup.tcp_min, setup.tcp_max);
        let sol_q = setup.home_q;
        let mut ik = IkParams::control_step(DT * cfg.robot.velocity_scale);
        ik.max_iters = 6;
        ik.rest = sol_q;
        let pad = gripper.pad_half_extents;
        let y_world = tcp_rot * Vector3::y();
        let corridor = FingerCorridor {
            closing_axis: [y_world.x, y_world.y],
            half_along: gripper.max_opening / 2.0 + 2.0 * pad.y + 0.004,
            half_across: pad.x + 0.004,
        };
        let pad_shape = SharedShape::cuboid(pad.x as f32, pad.y as f32, pad.z as f32);
        let palm = gripper.palm_half_extents;
        let palm_shape = SharedShape::cuboid(palm.x as f32, palm.y as f32, palm.z as f32);
        let link_shapes = link_hulls()?;
        let mut id_map = IdMap::new();
        id_map.add(BACKGROUND_ID, IdClass::Background)?;
        id_map.add(TABLE_ID, IdClass::Table)?;
        for id in ROBOT_IDS {
            id_map.add(id, IdClass::Robot)?;
        }
        for i in 0..cfg.num_objects() {
            id_map.add_object(OBJECT_ID_BASE + i as u16)?;
        }
        // Fail early on layouts that cannot be placed.
        scene::sample_layout(&cfg, &corridor, 0)
            .map_err(|e| SimError::config("objects", format!("{e}")))?;
        let bank = match &cfg.task_params.place_bank {
            Some(path) if cfg.task == TaskKind::Place => {
                let bank = StateBank::load(path)?;
                bank.check_compatible(&cfg)?;
                Some(bank)
            }
            _ => None,
        };
        let views = views::Views::new(&cfg, &gripper)?;
        let render = cfg.render;
        let look = EpisodeLook::nominal(&cfg);
        let state = SimState::at_home(
            &cfg,
            sol_q,
            gripper.max_opening,
            Vec::new(),
            TaskTargets {
                task: cfg.task,
                target: 0,
                held_cube: None,
            },
            0,
        );
        Ok(Self {
            kin,
            gripper,
            ik,
            dt: DT,
            tcp_rot,
            home_q: sol_q,
            corridor,
            tcp_min,
            tcp_max,
            pad_shape,
            palm_shape,
            link_shapes,
            state,
            shapes: Vec::new(),
            id_map,
            bank,
            needs_reset: true,
            render,
            look,
            noise_rng: ChaCha8Rng::seed_from_u64(0),
            obs_rng: ChaCha8Rng::seed_from_u64(0),
            views,
            state_buf: Vec::new(),
            cfg,
        })
    }

    /// The config.
    pub fn config(&self) -> &EnvConfig {
        &self.cfg
    }

    /// The segmentation id map (the same in every observation).
    pub fn id_map(&self) -> &IdMap {
        &self.id_map
    }

    /// The gripper model.
    pub fn gripper(&self) -> &GripperModel {
        &self.gripper
    }

    /// The kinematic chain.
    pub fn kinematics(&self) -> &PandaKinematics {
        &self.kin
    }

    /// The current simulator state.
    pub fn state(&self) -> &SimState {
        &self.state
    }

    /// Whether the episode has ended (or never started).
    pub fn needs_reset(&self) -> bool {
        self.needs_reset
    }

    /// Turns rendering on or off (off: observations carry empty views).
    pub fn set_render(&mut self, on: bool) {
        self.render = on;
    }

    /// TCP pose for joint positions `q`.
    pub fn tcp_pose(&self, q: &[f64; 7]) -> Isometry3<f64> {
        self.gripper.tcp(&self.kin.forward(q))
    }

    /// The true state for the expert and scoring.
    pub fn ground_truth(&self) -> GroundTruth<'_> {
        let p = self.gripper.pad_half_extents;
        GroundTruth {
            tcp: self.tcp_pose(&self.state.q),
            state: &self.state,
            tcp_min_z: self.tcp_min[2],
            max_step: self.cfg.robot.max_step,
            max_opening: self.gripper.max_opening,
            pad_half: [p.x, p.y, p.z],
        }
    }

    /// The current state if it is a Pick success (for building a Place state bank).
    pub fn pick_success_state(&self) -> Option<SimState> {
        let t = &self.state.targets;
        if t.task != TaskKind::Pick || self.state.objects.is_empty() {
            return None;
        }
        let tcp = self.tcp_pose(&self.state.q).translation.vector;
        let e = task::evaluate(
            &self.cfg,
            t,
            &self.state.objects,
            self.state.grasp.as_ref(),
            [tcp.x, tcp.y, tcp.z],
            false,
        );
        e.success.then(|| self.state.clone())
    }

    fn start_pick(&mut self, seed: u64, fixed_cube: Option<usize>) -> Result<(), SimError> {
        let layout = scene::sample_layout(&self.cfg, &self.corridor, seed)?;
        let mut rng = ChaCha8Rng::seed_from_u64(scene::sub_seed(seed, 2));
        let target = match (fixed_cube, self.cfg.target) {
            (Some(c), _) => c,
            (None, TargetMode::Fixed) => self.cfg.fixed_target,
            (None, TargetMode::Varying) => rng.random_range(0..self.cfg.cubes),
        };
        self.load_state(SimState::at_home(
            &self.cfg,
            self.home_q,
            self.gripper.max_opening,
            layout.objects,
            TaskTargets {
                task: TaskKind::Pick,
                target,
                held_cube: None,
            },
            seed,
        ));
        Ok(())
    }

    /// Installs a state (the object shapes are rebuilt; the episode is live).
    pub fn load_state(&mut self, state: SimState) {
        self.shapes = state
            .objects
            .iter()
            .map(|o| ObjectShape::new(&o.shape))
            .collect();
        self.state = state;
        self.needs_reset = false;
    }

    /// Turns a Pick success state into a Place start: picks the place target from `seed`.
    /// Returns `false` if no valid target exists (e.g. the fixed target is occupied).
    fn begin_place(&mut self, seed: u64) -> bool {
        let held = match self.state.grasp {
            Some(g) => g.object,
            None => return false,
        };
        let n = self.cfg.cubes + self.cfg.plates;
        let objs = &self.state.objects;
        let others: Vec<usize> = (0..n).filter(|&i| i != held).collect();
        // A target the held cube already hangs over would be solved by opening at once (7 % of
        // the expert's varying-target starts were): such a start is not a Place task.
        let tol = 2.0 * self.cfg.task_params.place_xy_tolerance;
        let h = objs[held].pos;
        let clear = |i: usize| {
            let p = objs[i].pos;
            ((p[0] - h[0]).powi(2) + (p[1] - h[1]).powi(2)).sqrt() > tol
        };
        let free = |i: usize| !objs.iter().any(|o| o.support == Support::Object(i)) && clear(i);
        let target = match self.cfg.target {
            TargetMode::Fixed => {
                let t = others[self.cfg.fixed_target.min(others.len() - 1)];
                if !free(t) {
                    return false;
                }
                t
            }
            TargetMode::Varying => {
                let cands: Vec<usize> = others.iter().copied().filter(|&i| free(i)).collect();
                if cands.is_empty() {
                    return false;
                }
                let mut rng = ChaCha8Rng::seed_from_u64(scene::sub_seed(seed, 3));
                cands[rng.random_range(0..cands.len())]
            }
        };
        self.state.targets = TaskTargets {
            task: TaskKind::Place,
            target,
            held_cube: Some(held),
        };
        for o in &mut self.state.objects {
            o.start_pos = o.pos;
        }
        self.state.steps = 0;
        self.state.qd = [0.0; 7];
        self.state.prev_action = [0.0; 4];
        self.state.seed = seed;
        self.needs_reset = false;
        true
    }

    fn start_from_bank(
        &mut self,
        bank: &StateBank,
        seed: u64,
        fixed_cube: Option<usize>,
    ) -> Result<(), SimError> {
        let idx: Vec<usize> = (0..bank.states.len())
            .filter(|&i| {
                fixed_cube.is_none_or(|c| bank.states[i].grasp.is_some_and(|g| g.object == c))
            })
            .collect();
        if idx.is_empty() {
            return Err(SimError::EmptyBank);
        }
        let mut rng = ChaCha8Rng::seed_from_u64(scene::sub_seed(seed, 4));
        for _ in 0..32 {
            let k = idx[rng.random_range(0..idx.len())];
            let st = bank.states[k].clone();
            self.load_state(st);
            if self.begin_place(rng.random()) {
                self.state.seed = seed;
                return Ok(());
            }
        }
        Err(SimError::StateMismatch {
            index: idx[0],
            reason: "no bank state with a free place target".into(),
        })
    }

    fn start_place(&mut self, seed: u64) -> Result<(), SimError> {
        let fixed_cube = (self.cfg.target == TargetMode::Fixed).then_some(0);
        if let Some(bank) = self.bank.take() {
            let res = self.start_from_bank(&bank, seed, fixed_cube);
            self.bank = Some(bank);
            return res;
        }
        // No bank: the scripted expert's Pick success from one of 16 seeds derived from this
        // one (no rendering).
        let render = self.render;
        self.render = false;
        let mut result = Err(SimError::EmptyBank);
        let mut expert = Expert::new();
        for k in 0..16u64 {
            let s = scene::sub_seed(seed, 100 + k);
            let ok = match state_bank::pick_succeeds(self, &mut expert, s, fixed_cube, 200) {
                Ok(ok) => ok,
                Err(e) => {
                    result = Err(e);
                    break;
                }
            };
            if ok && self.begin_place(s) {
                self.state.seed = seed;
                result = Ok(());
                break;
            }
        }
        self.render = render;
        result
    }

    fn sample_look(&mut self, seed: u64) {
        let mut rng = ChaCha8Rng::seed_from_u64(scene::sub_seed(seed, 5));
        let mut look = EpisodeLook::nominal(&self.cfg);
        if let Some(d) = &self.cfg.randomisation {
            let mut u = || rng.random_range(-1.0..=1.0f64);
            for o in &mut self.state.objects {
                for c in &mut o.colour {
                    let f = 1.0 + d.colour_jitter * u();
                    *c = (f64::from(*c) * f).round().clamp(0.0, 255.0) as u8;
                }
            }
            look.light_intensity *= 1.0 + d.light_jitter * u();
            look.ambient *= 1.0 + d.light_jitter * u();
            let a = d.light_direction_deg.to_radians();
            look.light_dir = [
                look.light_dir[0] + a * u(),
                look.light_dir[1] + a * u(),
                look.light_dir[2],
            ];
            for i in 0..3 {
                look.base_eye[i] += d.camera_position * u();
                look.base_look_at[i] += d.camera_look_at * u();
            }
            look.pixel_noise = d.pixel_noise;
        }
        self.look = look;
        self.noise_rng = ChaCha8Rng::seed_from_u64(scene::sub_seed(seed, 6));
    }

    /// Robot parts as pushers for joint positions `q`, opening and grasp.
    fn pushers(
        &self,
        q: &[f64; 7],
        opening: f64,
        grasp: Option<&Grasp>,
        objects: &[Object],
    ) -> Vec<Pusher> {
        let links = self.kin.link_poses(q);
        let flange = links[7] * self.kin.flange_offset();
        let mut out = Vec::with_capacity(12);
        for p in self.gripper.finger_poses(&flange, opening) {
            out.push(Pusher::new(self.pad_shape.clone(), p, true, None));
        }
        out.push(Pusher::new(
            self.palm_shape.clone(),
            self.gripper.palm_pose(&flange),
            true,
            None,
        ));
        for (k, shape, local) in &self.link_shapes {
            let pose = if *k == 8 {
                flange * local
            } else {
                links[*k] * local
            };
            out.push(Pusher::new(shape.clone(), pose, true, None));
        }
        if let Some(g) = grasp {
            let tcp = self.gripper.tcp(&flange);
            let o = &objects[g.object];
            let pos = tcp * Point3::new(g.rel[0], g.rel[1], g.rel[2]);
            let mut carried = o.clone();
            carried.pos = [pos.x, pos.y, pos.z];
            let pose = self.shapes[g.object].pose(&carried).cast::<f64>();
            out.push(Pusher::new(
                self.shapes[g.object].shape.clone(),
                pose,
                true,
                Some(g.object),
            ));
        }
        out
    }

    fn step_inner(&mut self, action: &Action) -> Result<Step, SimError> {
        if self.needs_reset {
            return Err(SimError::NeedsReset);
        }
        let a = action.sanitised()?;
        let q_old = self.state.q;
        let tcp_old = self.tcp_pose(&q_old);
        let held = self.state.grasp.map(|g| g.object);
        // Arm: TCP target from the current TCP, clamped to the workspace.
        let p = tcp_old.translation.vector;
        let ms = self.cfg.robot.max_step;
        let mut target = [
            p.x + f64::from(a.delta[0]) * ms,
            p.y + f64::from(a.delta[1]) * ms,
            p.z + f64::from(a.delta[2]) * ms,
        ];
        for (i, t) in target.iter_mut().enumerate() {
            *t = t.clamp(self.tcp_min[i], self.tcp_max[i]);
        }
        if let Some(g) = &self.state.grasp {
            // Keep the carried object above the table.
            // Its centre sits `rel.z` below the TCP (the approach axis points down).
            let tcp_above_bottom = self.state.objects[g.object].shape.half_height() + g.rel[2];
            target[2] = target[2].max(tcp_above_bottom + 0.001);
        }
        let grasp = self.state.grasp;
        let opening = self.state.opening;
        let mut q_new = q_old;
        let mut ik_limited = false;
        let mut pushers = Vec::new();
        for it in 0..4 {
            let tcp_t = Isometry3::from_parts(
                Translation3::new(target[0], target[1], target[2]),
                self.tcp_rot,
            );
            let sol = self
                .kin
                .solve_ik(&q_old, &self.gripper.flange_from_tcp(&tcp_t), &self.ik)?;
            q_new = sol.q;
            ik_limited = sol.position_error > 1e-3;
            pushers = self.pushers(&q_new, opening, grasp.as_ref(), &self.state.objects);
            let rep = contact::robot_contacts(
                &pushers,
                &mut self.state.objects,
                &self.shapes,
                held,
                false,
            );
            if rep.block <= 1e-4 || it == 3 {
                break;
            }
            target[2] += rep.block + 5e-4;
            ik_limited = true;
        }
        let rep =
            contact::robot_contacts(&pushers, &mut self.state.objects, &self.shapes, held, true);
        let mut moved = rep.moved;
        let tcp_new = self.tcp_pose(&q_new);
        if let Some(g) = &grasp {
            contact::carry(&mut self.state.objects, g, &tcp_new);
        }
        let fingers = contact::gripper_step(
            &self.gripper,
            &mut self.state.objects,
            tcp_new,
            grasp,
            opening,
            a.gripper > 0.0,
            self.dt,
        );
        let (opening, grasp) = (fingers.opening, fingers.grasp);
        if let Some(i) = fingers.moved {
            if !moved.contains(&i) {
                moved.push(i);
            }
        }
        let held = grasp.map(|g| g.object);
        contact::settle_after_step(&mut self.state.objects, &self.shapes, held, &mut moved);
        // Bookkeeping.
        let st = &mut self.state;
        for j in 0..7 {
            st.qd[j] = (q_new[j] - q_old[j]) / self.dt;
        }
        st.q = q_new;
        st.opening = opening;
        st.grasp = grasp;
        st.prev_action = a.to_array();
        st.steps += 1;
        let t = tcp_new.translation.vector;
        let tcp = [t.x, t.y, t.z];
        let eval = task::evaluate(
            &self.cfg,
            &st.targets,
            &st.objects,
            st.grasp.as_ref(),
            tcp,
            a.gripper <= 0.0,
        );
        let terminated =
            eval.success || (eval.displaced && self.cfg.task_params.terminate_on_displacement);
        let truncated = !terminated && st.steps >= self.cfg.episode_steps();
        self.needs_reset = terminated || truncated;
        let info = StepInfo {
            success: eval.success,
            displaced: eval.displaced,
            grasped: st.grasp.is_some(),
            elapsed_steps: st.steps,
            max_displacement: eval.max_displacement as f32,
            tcp_to_target: eval.distance as f32,
            ik_limited,
        };
        let obs = self.observe()?;
        Ok(Step {
            obs,
            reward: eval.reward,
            terminated,
            truncated,
            info,
            final_obs: None,
        })
    }

    /// Builds the observation of the current state (renders if rendering is on).
    ///
    /// # Errors
    /// [`SimError::Config`] if a (jittered) camera pose is degenerate.
    pub fn observe(&mut self) -> Result<Observation, SimError> {
        self.obs_rng = self.noise_rng.clone();
        let tcp = self.tcp_pose(&self.state.q);
        let t = tcp.translation.vector;
        let qt = tcp.rotation.quaternion();
        let st = &self.state;
        let f = |v: &[f64; 7]| {
            let mut o = [0f32; 7];
            for j in 0..7 {
                o[j] = v[j] as f32;
            }
            o
        };
        let proprio = Proprio {
            q: f(&st.q),
            qd: f(&st.qd),
            ee_pos: [t.x as f32, t.y as f32, t.z as f32],
            ee_quat: [qt.w as f32, qt.i as f32, qt.j as f32, qt.k as f32],
            prev_action: st.prev_action,
            grasped: st.grasp.is_some(),
        };
        task::write_state(
            &self.cfg,
            &st.targets,
            &st.objects,
            st.grasp.as_ref(),
            [t.x, t.y, t.z],
            st.opening,
            &mut self.state_buf,
        );
        let interest = match st.targets.held_cube {
            Some(h) => vec![st.targets.target, h],
            None => vec![st.targets.target],
        };
        let (base, wrist) = if self.render {
            self.render_views()?
        } else {
            (View::default(), View::default())
        };
        Ok(Observation {
            base,
            wrist,
            proprio,
            target: self.state.targets.target,
            interest,
            id_map: self.id_map.clone(),
            state: Some(self.state_buf.clone()),
        })
    }

    fn render_views(&mut self) -> Result<(View, View), SimError> {
        let links = self.kin.link_poses(&self.state.q);
        let scene = views::SceneRef {
            links: &links,
            flange: links[7] * self.kin.flange_offset(),
            opening: self.state.opening,
            objects: &self.state.objects,
            look: &self.look,
        };
        self.views
            .render(&self.cfg, &self.gripper, &scene, &mut self.noise_rng)
    }
}

/// Convex hulls of the Panda's link meshes 1–7 (link frame index, shape, local pose), built
/// once per process. Used only for pushing objects.
fn link_hulls() -> Result<Vec<(usize, SharedShape, Isometry3<f64>)>, SimError> {
    static HULLS: std::sync::OnceLock<Result<Vec<SharedShape>, String>> =
        std::sync::OnceLock::new();
    let hulls = HULLS.get_or_init(|| {
        let meshes = crate::mesh::panda_link_meshes().map_err(|e| e.to_string())?;
        meshes
            .iter()
            .enumerate()
            .skip(1)
            .map(|(i, m)| {
                let pts: Vec<parry3d::math::Point<f32>> = m
                    .positions()
                    .iter()
                    .map(|p| parry3d::math::Point::new(p[0], p[1], p[2]))
                    .collect();
                SharedShape::convex_hull(&pts).ok_or_else(|| format!("no convex hull for link {i}"))
            })
            .collect()
    });
    match hulls {
        Ok(h) => Ok(h
            .iter()
            .enumerate()
            .map(|(k, s)| (k + 1, s.clone(), Isometry3::identity()))
            .collect()),
        Err(e) => Err(SimError::Assets(e.clone())),
    }
}

/// What [`SimEnv`]'s [`Env::snapshot`] keeps: the state, the episode's look and where the
/// pixel noise stood before the last observation (the object shapes and views follow).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct SimSnapshot {
    state: SimState,
    look: EpisodeLook,
    obs_rng: RngWords,
    needs_reset: bool,
    render: bool,
}

/// A ChaCha8 generator's position, exactly (its word position as two `u64`s: JSON numbers
/// stop at 64 bits).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
struct RngWords {
    seed: [u8; 32],
    stream: u64,
    word_pos: [u64; 2],
}

impl RngWords {
    fn of(rng: &ChaCha8Rng) -> Self {
        let w = rng.get_word_pos();
        Self {
            seed: rng.get_seed(),
            stream: rng.get_stream(),
            word_pos: [(w >> 64) as u64, w as u64],
        }
    }

    fn rng(&self) -> ChaCha8Rng {
        let mut r = ChaCha8Rng::from_seed(self.seed);
        r.set_stream(self.stream);
        r.set_word_pos((u128::from(self.word_pos[0]) << 64) | u128::from(self.word_pos[1]));
        r
    }
}

impl Env for SimEnv {
    fn reset(&mut self, seed: u64) -> Result<Observation, SimError> {
        match self.cfg.task {
            TaskKind::Pick => self.start_pick(seed, None)?,
            TaskKind::Place => self.start_place(seed)?,
        }
        self.sample_look(seed);
        self.observe()
    }

    fn step(&mut self, action: &Action) -> Result<Step, SimError> {
        self.step_inner(action)
    }

    fn snapshot(&self) -> Option<EnvSnapshot> {
        EnvSnapshot::of(&SimSnapshot {
            state: self.state.clone(),
            look: self.look,
            obs_rng: RngWords::of(&self.obs_rng),
            needs_reset: self.needs_reset,
            render: self.render,
        })
        .ok()
    }

    fn restore(&mut self, snapshot: &EnvSnapshot) -> Result<Observation, SimError> {
        let s: SimSnapshot = snapshot.read()?;
        let st = &s.state;
        let cfg = &self.cfg;
        if st.cubes != cfg.cubes
            || st.plates != cfg.plates
            || st.objects.len() != cfg.num_objects()
            || st.targets.task != cfg.task
        {
            return Err(SimError::Snapshot(format!(
                "a {:?} episode with {} cubes, {} plates and {} objects, but the config has \
                 {:?}, {}, {} and {}",
                st.targets.task,
                st.cubes,
                st.plates,
                st.objects.len(),
                cfg.task,
                cfg.cubes,
                cfg.plates,
                cfg.num_objects()
            )));
        }
        self.load_state(s.state);
        self.needs_reset = s.needs_reset;
        self.look = s.look;
        self.render = s.render;
        self.noise_rng = s.obs_rng.rng();
        self.observe()
    }
}

impl PickEpisodes for SimEnv {
    fn config(&self) -> &EnvConfig {
        &self.cfg
    }

    fn start_pick(&mut self, seed: u64, cube: Option<usize>) -> Result<(), SimError> {
        SimEnv::start_pick(self, seed, cube)
    }

    fn ground_truth(&self) -> GroundTruth<'_> {
        SimEnv::ground_truth(self)
    }

    fn step_pick(&mut self, action: &Action) -> Result<Step, SimError> {
        self.step_inner(action)
    }
}
