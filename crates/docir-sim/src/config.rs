//! Environment configuration: serde + TOML, every field defaulted.
//!
//! A TOML file only needs the fields that differ from [`EnvConfig::default`]:
//!
//! ```toml
//! task = "place"          # "pick" | "place"
//! target = "fixed"        # "fixed" | "varying"
//! cubes = 3
//! plates = 2
//! width = 128
//! height = 128
//!
//! [objects]
//! region = { x = [0.32, 0.62], y = [-0.22, 0.22] }
//! ```
//!
//! [`EnvConfig::validate`] rejects impossible configs (objects that cannot fit, colours the
//! palette does not define, cameras outside the scene) with a [`SimError`] naming the field.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::SimError;

/// Fixed-size head of the privileged state vector (before 3 values per other object):
/// `tcp (3), opening (1), grasped (1), object (3), object − tcp (3), goal (3), goal − object (3)`.
/// Here, with the dimensions it sets, so that the config does not import the task module
/// that imports it ([`crate::task::write_state`] writes the vector).
pub const STATE_HEAD: usize = 17;

/// Which skill the episode asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum TaskKind {
    /// Grasp the target cube and lift it.
    #[default]
    Pick,
    /// Starting with a cube in hand, put it on the target cube or plate and release it.
    Place,
}

/// Whether the object of interest changes between episodes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum TargetMode {
    /// The same object (by index, [`EnvConfig::fixed_target`]) every episode.
    Fixed,
    /// A new random object each episode.
    #[default]
    Varying,
}

/// Out-of-distribution evaluation variants (the paper's Table 3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum OodMode {
    /// The training distribution.
    #[default]
    None,
    /// Cubes and plates take colours from the unseen palette.
    UnseenColours,
    /// Extra distractor objects of other shapes and colours ([`ObjectConfig::distractors`]).
    Distractors,
}

/// The gripper model mounted on the flange.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum GripperPreset {
    /// Robotiq 2F-140 (the paper's gripper): stroke 0-0.140 m.
    #[default]
    Robotiq2f140,
    /// Franka Hand: stroke 0-0.08 m.
    FrankaHand,
}

/// A named sRGB colour.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct NamedColour {
    /// The name configs refer to.
    pub name: String,
    /// sRGB, 0-255.
    pub rgb: [u8; 3],
}

fn named(name: &str, rgb: [u8; 3]) -> NamedColour {
    NamedColour {
        name: name.to_string(),
        rgb,
    }
}

/// The colour table and which colours each object kind uses.
///
/// Object `i` of a kind takes the `i`-th name of that kind's list (fixed colours, so a fixed
/// target is always the same-coloured cube), unless [`PaletteConfig::shuffle`] is set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PaletteConfig {
    /// Every colour a list below may name.
    pub colours: Vec<NamedColour>,
    /// Training cube colours, one per cube index.
    pub cubes: Vec<String>,
    /// Training plate colours, one per plate index.
    pub plates: Vec<String>,
    /// Cube colours for [`OodMode::UnseenColours`] (disjoint from the training ones).
    pub unseen_cubes: Vec<String>,
    /// Plate colours for [`OodMode::UnseenColours`].
    pub unseen_plates: Vec<String>,
    /// Distractor colours for [`OodMode::Distractors`].
    pub distractors: Vec<String>,
    /// Table colour.
    pub table: String,
    /// Background (floor/sky) colour.
    pub background: String,
    /// Robot link colour.
    pub robot: String,
    /// Finger colour.
    pub fingers: String,
    /// Permute the colours of each kind per episode (seeded).
    pub shuffle: bool,
}

impl Default for PaletteConfig {
    fn default() -> Self {
        let colours = vec![
            named("red", [200, 40, 40]),
            named("green", [40, 170, 60]),
            named("blue", [40, 70, 210]),
            named("yellow", [225, 200, 40]),
            named("magenta", [200, 50, 190]),
            named("white", [235, 235, 235]),
            named("orange", [240, 130, 30]),
            named("cyan", [40, 200, 210]),
            named("purple", [120, 60, 170]),
            named("pink", [250, 150, 180]),
            named("lime", [160, 230, 60]),
            named("navy", [20, 30, 100]),
            named("teal", [20, 120, 110]),
            named("olive", [120, 120, 30]),
            named("maroon", [110, 20, 30]),
            named("gold", [200, 160, 80]),
            named("lavender", [180, 170, 240]),
            named("salmon", [240, 120, 100]),
            named("sky", [110, 180, 240]),
            named("black", [25, 25, 25]),
            named("brown", [110, 70, 40]),
            named("mint", [150, 240, 190]),
            named("table", [150, 125, 95]),
            named("background", [205, 210, 218]),
            named("robot", [230, 232, 236]),
            named("fingers", [60, 60, 64]),
        ];
        let names = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        Self {
            colours,
            cubes: names(&["red", "green", "blue", "yellow", "magenta"]),
            plates: names(&["white", "orange", "cyan", "purple"]),
            unseen_cubes: names(&["pink", "lime", "navy", "teal", "olive"]),
            unseen_plates: names(&["maroon", "gold", "lavender", "salmon"]),
            distractors: names(&["sky", "black", "brown", "mint"]),
            table: "table".into(),
            background: "background".into(),
            robot: "robot".into(),
            fingers: "fingers".into(),
            shuffle: false,
        }
    }
}

impl PaletteConfig {
    /// Looks a colour up by name.
    ///
    /// # Errors
    /// [`SimError::UnknownColour`] naming `field`.
    pub fn resolve(&self, name: &str, field: &str) -> Result<[u8; 3], SimError> {
        self.colours
            .iter()
            .find(|c| c.name == name)
            .map(|c| c.rgb)
            .ok_or_else(|| SimError::UnknownColour {
                name: name.to_string(),
                field: field.to_string(),
                known: self
                    .colours
                    .iter()
                    .map(|c| c.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", "),
            })
    }

    /// Resolves a list of names.
    ///
    /// # Errors
    /// As [`PaletteConfig::resolve`].
    pub fn resolve_all(&self, names: &[String], field: &str) -> Result<Vec<[u8; 3]>, SimError> {
        names.iter().map(|n| self.resolve(n, field)).collect()
    }

    /// The name among `names` whose palette colour is nearest to `colour` (squared RGB
    /// distance): how a rendered object is named by its colour class.
    pub fn nearest_name<'a>(&self, colour: [u8; 3], names: &'a [String]) -> Option<&'a str> {
        names
            .iter()
            .filter_map(|n| self.resolve(n, "").ok().map(|c| (n, c)))
            .min_by_key(|(_, c)| {
                (0..3)
                    .map(|k| (i32::from(c[k]) - i32::from(colour[k])).pow(2))
                    .sum::<i32>()
            })
            .map(|(n, _)| n.as_str())
    }
}

/// An axis-aligned rectangle on the table (world x/y, metres).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Region {
    /// `[min, max]` along world x (forward from the robot base).
    pub x: [f64; 2],
    /// `[min, max]` along world y.
    pub y: [f64; 2],
}

/// Object sizes, counts of distractors and where objects are placed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ObjectConfig {
    /// Cube edge length (m).
    pub cube_size: f64,
    /// Plate radius range `[min, max]` (m), sampled per episode.
    pub plate_radius: [f64; 2],
    /// Plate thickness (m).
    pub plate_height: f64,
    /// Where object centres are placed (the reachable area in front of the robot).
    pub region: Region,
    /// Minimum gap between object footprints (m); it must leave room for the open fingers.
    pub min_separation: f64,
    /// Probability that a cube starts resting on a free plate.
    pub cube_on_plate: f64,
    /// Random yaw range of cubes, ± degrees.
    pub cube_yaw_deg: f64,
    /// Number of distractors with [`OodMode::Distractors`].
    pub distractors: usize,
    /// Distractor size scale range `[min, max]` (characteristic radius, m).
    pub distractor_size: [f64; 2],
    /// Placement attempts before giving up with [`SimError::Placement`].
    pub placement_attempts: usize,
}

impl Default for ObjectConfig {
    fn default() -> Self {
        Self {
            cube_size: 0.04,
            plate_radius: [0.05, 0.06],
            plate_height: 0.012,
            region: Region {
                x: [0.30, 0.62],
                y: [-0.24, 0.24],
            },
            min_separation: 0.045,
            cube_on_plate: 0.15,
            cube_yaw_deg: 0.0,
            distractors: 3,
            distractor_size: [0.018, 0.028],
            placement_attempts: 2000,
        }
    }
}

/// Robot control and gripper.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RobotConfig {
    /// Gripper preset.
    pub gripper: GripperPreset,
    /// TCP displacement per step at |action| = 1 (m).
    pub max_step: f64,
    /// Finger opening speed (m/s, total opening); `None`: the preset's.
    pub gripper_speed: Option<f64>,
    /// TCP position at reset (world, m); the arm reaches it by IK from [`RobotConfig::home_q`].
    pub home_tcp: [f64; 3],
    /// Seed posture of the home IK solve (rad).
    pub home_q: [f64; 7],
    /// Fraction of the URDF velocity limits the IK step may use.
    pub velocity_scale: f64,
    /// The TCP is kept inside this box (world frame): `[x_min, y_min, z_min]`.
    pub workspace_min: [f64; 3],
    /// The TCP is kept inside this box (world frame): `[x_max, y_max, z_max]`.
    pub workspace_max: [f64; 3],
}

impl Default for RobotConfig {
    fn default() -> Self {
        Self {
            gripper: GripperPreset::Robotiq2f140,
            max_step: 0.025,
            gripper_speed: None,
            home_tcp: [0.45, 0.0, 0.22],
            home_q: crate::kinematics::REST_POSTURE,
            velocity_scale: 1.0,
            workspace_min: [0.15, -0.45, 0.0],
            workspace_max: [0.80, 0.45, 0.55],
        }
    }
}

/// A fixed camera looking from `eye` at `look_at`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraConfig {
    /// Camera centre. Base camera: world frame. Wrist camera: TCP frame (z = approach).
    pub eye: [f64; 3],
    /// A point the optical axis passes through (same frame as `eye`).
    pub look_at: [f64; 3],
    /// Approximate up direction (same frame).
    pub up: [f64; 3],
    /// Vertical field of view (degrees).
    pub fov_deg: f64,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CamerasConfig::default().base
    }
}

/// Both cameras.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CamerasConfig {
    /// Base camera (world frame).
    pub base: CameraConfig,
    /// Wrist camera (TCP frame: z along the approach axis, y along the closing axis).
    pub wrist: CameraConfig,
    /// Near clipping distance (m).
    pub near: f64,
    /// Far clipping distance (m).
    pub far: f64,
}

impl Default for CamerasConfig {
    fn default() -> Self {
        Self {
            base: CameraConfig {
                eye: [0.20, 0.32, 0.30],
                look_at: [0.48, -0.04, 0.0],
                up: [0.0, 0.0, 1.0],
                fov_deg: 90.0,
            },
            wrist: CameraConfig {
                eye: [-0.13, 0.0, -0.07],
                look_at: [0.0, 0.0, 0.12],
                up: [-1.0, 0.0, 0.0],
                fov_deg: 90.0,
            },
            near: 0.01,
            far: 4.0,
        }
    }
}

/// Optional domain randomisation for sim-to-real, sampled per episode (pixel noise per frame),
/// all from the episode seed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DomainRandomisation {
    /// Per-object, per-channel multiplicative colour jitter (±fraction).
    pub colour_jitter: f64,
    /// Light intensity jitter (±fraction).
    pub light_jitter: f64,
    /// Light direction jitter (± degrees).
    pub light_direction_deg: f64,
    /// Camera position jitter (± m, each axis).
    pub camera_position: f64,
    /// Camera look-at jitter (± m, each axis).
    pub camera_look_at: f64,
    /// Gaussian-ish pixel noise amplitude (± levels of 255).
    pub pixel_noise: f64,
}

impl Default for DomainRandomisation {
    fn default() -> Self {
        Self {
            colour_jitter: 0.1,
            light_jitter: 0.2,
            light_direction_deg: 15.0,
            camera_position: 0.01,
            camera_look_at: 0.01,
            pixel_noise: 6.0,
        }
    }
}

/// Task thresholds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TaskConfig {
    /// Pick success: lift above the start height (m).
    pub lift_height: f64,
    /// Other objects moved more than this (m, horizontal + vertical) count as displaced.
    pub displacement_tolerance: f64,
    /// End the episode (terminated, not success) as soon as something is displaced.
    pub terminate_on_displacement: bool,
    /// Place success: the released cube's centre within this horizontal distance of the
    /// target's centre (m).
    pub place_xy_tolerance: f64,
    /// Place start states: a state bank file; `None` generates each start state by running the
    /// scripted expert on Pick from the episode seed (deterministic, no rendering).
    pub place_bank: Option<PathBuf>,
    /// How Pick's dense reward pays for lifting a held cube.
    pub pick_shaping: PickShaping,
}

/// How Pick's dense reward pays for lifting the held cube ([`crate::task::evaluate`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum PickShaping {
    /// `(reach + held + 2·lift) / 4` with `lift = clamp(Δz / lift_height, 0, 1)` while held:
    /// holding the cube where it lies earns about half of success's reward per step, and each
    /// centimetre of lift a tenth.
    #[default]
    LiftProgress,
    /// `(reach + held + lift) / 3` with `lift = 1 − tanh(5‖cube − goal‖)` and the goal
    /// `lift_height + 1 cm` above the start, ManiSkill's form (the reward before 2026-12-15):
    /// holding the cube where it lies already earns 0.89 of success's reward per step, a
    /// plateau where PPO stopped in 3 of 6 fixed-target DOCIR runs (held, pushed along the
    /// table, never lifted: docs/RESULTS.md).
    GoalDistance,
}

impl PickShaping {
    /// `lift-progress` | `goal-distance`.
    pub const fn name(self) -> &'static str {
        match self {
            PickShaping::LiftProgress => "lift-progress",
            PickShaping::GoalDistance => "goal-distance",
        }
    }
}

impl Default for TaskConfig {
    fn default() -> Self {
        Self {
            lift_height: 0.05,
            displacement_tolerance: 0.02,
            terminate_on_displacement: true,
            place_xy_tolerance: 0.025,
            place_bank: None,
            pick_shaping: PickShaping::default(),
        }
    }
}

/// Everything that defines an environment. `Default` is the paper's training setting for Pick
/// with a varying target in the (2 cubes, 1 plate) scene at 64×64.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnvConfig {
    /// Pick or Place.
    pub task: TaskKind,
    /// Fixed or varying object of interest.
    pub target: TargetMode,
    /// With [`TargetMode::Fixed`]: Pick: the cube index; Place: the index of the place target
    /// among the other objects (cubes then plates, the held cube excluded).
    pub fixed_target: usize,
    /// Number of cubes (≥ 1; Place needs ≥ 1 other object).
    pub cubes: usize,
    /// Number of plates.
    pub plates: usize,
    /// Image width (pixels).
    pub width: usize,
    /// Image height (pixels).
    pub height: usize,
    /// Episode length limit (steps); 0 means the task default (100 for both tasks).
    pub max_steps: u32,
    /// Render RGB and segmentation each step (`false`: state-only, views are empty).
    pub render: bool,
    /// Out-of-distribution variant.
    pub ood: OodMode,
    /// Colours.
    pub palette: PaletteConfig,
    /// Objects and placement.
    pub objects: ObjectConfig,
    /// Robot and control.
    pub robot: RobotConfig,
    /// Cameras.
    pub cameras: CamerasConfig,
    /// Optional domain randomisation.
    pub randomisation: Option<DomainRandomisation>,
    /// Task thresholds.
    pub task_params: TaskConfig,
}

impl Default for EnvConfig {
    fn default() -> Self {
        Self {
            task: TaskKind::Pick,
            target: TargetMode::Varying,
            fixed_target: 0,
            cubes: 2,
            plates: 1,
            width: 64,
            height: 64,
            max_steps: 0,
            render: true,
            ood: OodMode::None,
            palette: PaletteConfig::default(),
            objects: ObjectConfig::default(),
            robot: RobotConfig::default(),
            cameras: CamerasConfig::default(),
            randomisation: None,
            task_params: TaskConfig::default(),
        }
    }
}

/// The scene sizes of the paper: (cubes, plates).
pub const SCENE_SIZES: [(usize, usize); 4] = [(2, 1), (3, 2), (4, 3), (5, 4)];

/// Half-extent of the region of the world cameras may sit in (|x|, |y| ≤ this, 0 < z ≤ 3).
const SCENE_HALF_EXTENT: f64 = 3.0;

impl EnvConfig {
    /// A default config for `task` with `cubes` cubes and `plates` plates.
    pub fn with_scene(task: TaskKind, target: TargetMode, cubes: usize, plates: usize) -> Self {
        Self {
            task,
            target,
            cubes,
            plates,
            ..Self::default()
        }
    }

    /// Parses TOML text (missing fields take their defaults) and validates it.
    ///
    /// # Errors
    /// [`SimError::ConfigParse`] for malformed TOML or unknown fields, then as
    /// [`EnvConfig::validate`].
    pub fn from_toml_str(text: &str) -> Result<Self, SimError> {
        Self::parse(text, "<string>")
    }

    /// Reads and validates a TOML file.
    ///
    /// # Errors
    /// [`SimError::Io`] if the file cannot be read, otherwise as [`EnvConfig::from_toml_str`].
    pub fn from_toml_file(path: &Path) -> Result<Self, SimError> {
        let text = std::fs::read_to_string(path).map_err(|source| SimError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text, &path.display().to_string())
    }

    fn parse(text: &str, source_name: &str) -> Result<Self, SimError> {
        let cfg: Self = toml::from_str(text).map_err(|e| SimError::ConfigParse {
            source_name: source_name.to_string(),
            message: e.to_string(),
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Serialises to TOML.
    ///
    /// # Errors
    /// [`SimError::Config`] if a value cannot be represented (never for valid configs).
    pub fn to_toml_string(&self) -> Result<String, SimError> {
        toml::to_string(self).map_err(|e| SimError::config("<config>", e.to_string()))
    }

    /// The episode step limit.
    pub fn episode_steps(&self) -> u32 {
        if self.max_steps > 0 {
            self.max_steps
        } else {
            100
        }
    }

    /// Number of distractor objects this config adds.
    pub fn num_distractors(&self) -> usize {
        if self.ood == OodMode::Distractors {
            self.objects.distractors
        } else {
            0
        }
    }

    /// Total number of objects in the scene (cubes, plates, distractors).
    pub fn num_objects(&self) -> usize {
        self.cubes + self.plates + self.num_distractors()
    }

    /// Length of [`crate::env::Observation::state`] for this config.
    pub fn state_dim(&self) -> usize {
        STATE_HEAD + 3 * (self.num_objects() - 1)
    }

    /// Checks the config for anything that cannot work.
    ///
    /// # Errors
    /// [`SimError::Config`] naming the field, [`SimError::UnknownColour`] for palette names.
    pub fn validate(&self) -> Result<(), SimError> {
        fn err(field: &str, reason: impl Into<String>) -> SimError {
            SimError::config(field, reason)
        }
        if self.cubes == 0 {
            return Err(err("cubes", "at least one cube is needed"));
        }
        if self.task == TaskKind::Place && self.cubes + self.plates < 2 {
            return Err(err(
                "plates",
                "Place needs a target besides the held cube (cubes + plates >= 2)",
            ));
        }
        if self.num_objects() > docir_mask::MAX_OBJECTS {
            return Err(err(
                "cubes",
                format!(
                    "{} objects exceed docir-mask's limit of {}",
                    self.num_objects(),
                    docir_mask::MAX_OBJECTS
                ),
            ));
        }
        if self.width == 0 || self.height == 0 || self.width > 4096 || self.height > 4096 {
            return Err(err(
                "width",
                format!("image size {}x{} must be 1..=4096", self.width, self.height),
            ));
        }
        if self.target == TargetMode::Fixed {
            let count = match self.task {
                TaskKind::Pick => self.cubes,
                TaskKind::Place => self.cubes + self.plates - 1,
            };
            if self.fixed_target >= count {
                return Err(err(
                    "fixed_target",
                    format!(
                        "index {} but only {count} candidate targets",
                        self.fixed_target
                    ),
                ));
            }
        }
        // Palette: every list entry must exist and lists must cover every object.
        let p = &self.palette;
        let lists: [(&[String], &str, usize); 5] = [
            (&p.cubes, "palette.cubes", self.cubes),
            (&p.plates, "palette.plates", self.plates),
            (&p.unseen_cubes, "palette.unseen_cubes", self.cubes),
            (&p.unseen_plates, "palette.unseen_plates", self.plates),
            (&p.distractors, "palette.distractors", 1),
        ];
        for (names, field, needed) in lists {
            p.resolve_all(names, field)?;
            let needed = if field == "palette.distractors" {
                usize::from(self.num_distractors() > 0)
            } else if field.starts_with("palette.unseen") && self.ood != OodMode::UnseenColours {
                0
            } else {
                needed
            };
            if names.len() < needed {
                return Err(err(
                    field,
                    format!("{} colours for {needed} objects", names.len()),
                ));
            }
        }
        for (name, field) in [
            (&p.table, "palette.table"),
            (&p.background, "palette.background"),
            (&p.robot, "palette.robot"),
            (&p.fingers, "palette.fingers"),
        ] {
            p.resolve(name, field)?;
        }
        // Objects.
        let o = &self.objects;
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !positive(o.cube_size) || o.cube_size > 0.1 {
            return Err(err("objects.cube_size", "must be in (0, 0.1] m"));
        }
        if !positive(o.plate_radius[0]) || o.plate_radius[1] < o.plate_radius[0] {
            return Err(err("objects.plate_radius", "must be 0 < min <= max"));
        }
        if !positive(o.plate_height) {
            return Err(err("objects.plate_height", "must be > 0"));
        }
        if !positive(o.distractor_size[0]) || o.distractor_size[1] < o.distractor_size[0] {
            return Err(err("objects.distractor_size", "must be 0 < min <= max"));
        }
        if !(o.min_separation.is_finite() && o.min_separation >= 0.0) {
            return Err(err("objects.min_separation", "must be >= 0"));
        }
        if !(0.0..=1.0).contains(&o.cube_on_plate) {
            return Err(err(
                "objects.cube_on_plate",
                "probability must be in [0, 1]",
            ));
        }
        if !(o.cube_yaw_deg.is_finite() && (0.0..=45.0).contains(&o.cube_yaw_deg)) {
            return Err(err("objects.cube_yaw_deg", "must be in [0, 45]"));
        }
        let r = o.region;
        if !(r.x.iter().chain(r.y.iter()).all(|v| v.is_finite())
            && r.x[0] < r.x[1]
            && r.y[0] < r.y[1])
        {
            return Err(err("objects.region", "needs finite min < max on x and y"));
        }
        // Reachability: the Panda reaches about 0.85 m; keep objects well inside it.
        for (x, y) in [
            (r.x[0], r.y[0]),
            (r.x[0], r.y[1]),
            (r.x[1], r.y[0]),
            (r.x[1], r.y[1]),
        ] {
            let d = (x * x + y * y).sqrt();
            if !(0.2..=0.75).contains(&d) {
                return Err(err(
                    "objects.region",
                    format!("corner ({x}, {y}) is {d:.3} m from the base; keep 0.2-0.75 m"),
                ));
            }
        }
        // A fast area bound; placement itself reports what it cannot do.
        let footprint = |rad: f64| {
            let s = 2.0 * rad + o.min_separation;
            s * s
        };
        let need = self.cubes as f64 * footprint(o.cube_size * core::f64::consts::FRAC_1_SQRT_2)
            + self.plates as f64 * footprint(o.plate_radius[1])
            + self.num_distractors() as f64 * footprint(o.distractor_size[1]);
        let have = (r.x[1] - r.x[0] + 2.0 * o.plate_radius[1])
            * (r.y[1] - r.y[0] + 2.0 * o.plate_radius[1]);
        if need > 0.8 * have {
            return Err(err(
                "objects.region",
                format!(
                    "{} objects need about {need:.3} m^2 but the region offers {have:.3} m^2",
                    self.num_objects()
                ),
            ));
        }
        // Robot.
        let rb = &self.robot;
        if !(positive(rb.max_step) && rb.max_step <= 0.1) {
            return Err(err("robot.max_step", "must be in (0, 0.1] m"));
        }
        if rb.gripper_speed.is_some_and(|v| !positive(v)) {
            return Err(err("robot.gripper_speed", "must be > 0"));
        }
        if rb.home_tcp.iter().any(|v| !v.is_finite()) || rb.home_tcp[2] < 0.05 {
            return Err(err(
                "robot.home_tcp",
                "must be finite and at least 0.05 m above the table",
            ));
        }
        if !(positive(rb.velocity_scale) && rb.velocity_scale <= 1.0) {
            return Err(err("robot.velocity_scale", "must be in (0, 1]"));
        }
        if rb.home_q.iter().any(|v| !v.is_finite()) {
            return Err(err("robot.home_q", "must be finite"));
        }
        for i in 0..3 {
            if !(rb.workspace_min[i].is_finite()
                && rb.workspace_max[i].is_finite()
                && rb.workspace_min[i] < rb.workspace_max[i])
            {
                return Err(err(
                    "robot.workspace_min",
                    "needs finite min < max per axis",
                ));
            }
        }
        // Cameras.
        let c = &self.cameras;
        let cam_ok = |cam: &CameraConfig, field: &str, world: bool| -> Result<(), SimError> {
            let v = cam.eye.iter().chain(&cam.look_at).chain(&cam.up);
            if v.clone().any(|x| !x.is_finite()) {
                return Err(err(field, "eye, look_at and up must be finite"));
            }
            if !(cam.fov_deg > 10.0 && cam.fov_deg < 170.0) {
                return Err(err(field, "fov_deg must be in (10, 170)"));
            }
            let d = [
                cam.look_at[0] - cam.eye[0],
                cam.look_at[1] - cam.eye[1],
                cam.look_at[2] - cam.eye[2],
            ];
            let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            if n < 1e-6 {
                return Err(err(field, "look_at equals eye"));
            }
            let cross = [
                d[1] * cam.up[2] - d[2] * cam.up[1],
                d[2] * cam.up[0] - d[0] * cam.up[2],
                d[0] * cam.up[1] - d[1] * cam.up[0],
            ];
            let cn = (cross[0] * cross[0] + cross[1] * cross[1] + cross[2] * cross[2]).sqrt();
            if cn < 1e-6 * n {
                return Err(err(field, "up is parallel to the viewing direction"));
            }
            if world {
                let [x, y, z] = cam.eye;
                if x.abs() > SCENE_HALF_EXTENT || y.abs() > SCENE_HALF_EXTENT || z <= 0.0 || z > 3.0
                {
                    return Err(err(
                        field,
                        format!("eye ({x}, {y}, {z}) is outside the scene (|x|,|y| <= 3 m, 0 < z <= 3 m)"),
                    ));
                }
            } else if cam.eye.iter().map(|v| v * v).sum::<f64>().sqrt() > 0.5 {
                return Err(err(field, "wrist camera must be within 0.5 m of the TCP"));
            }
            Ok(())
        };
        cam_ok(&c.base, "cameras.base", true)?;
        cam_ok(&c.wrist, "cameras.wrist", false)?;
        // The base camera must look towards the workspace.
        let centre = [(r.x[0] + r.x[1]) / 2.0, (r.y[0] + r.y[1]) / 2.0, 0.0];
        let b = &c.base;
        let to_c: Vec<f64> = (0..3).map(|i| centre[i] - b.eye[i]).collect();
        let dir: Vec<f64> = (0..3).map(|i| b.look_at[i] - b.eye[i]).collect();
        let dot: f64 = (0..3).map(|i| to_c[i] * dir[i]).sum();
        let cos = dot
            / (to_c.iter().map(|v| v * v).sum::<f64>().sqrt()
                * dir.iter().map(|v| v * v).sum::<f64>().sqrt());
        if cos.is_nan() || cos <= (b.fov_deg.to_radians() / 2.0).cos() {
            return Err(err(
                "cameras.base",
                "the workspace centre is outside the base camera's field of view",
            ));
        }
        if !(positive(c.near) && c.far > c.near && c.far.is_finite()) {
            return Err(err("cameras.near", "need 0 < near < far"));
        }
        if let Some(d) = &self.randomisation {
            let vals = [
                d.colour_jitter,
                d.light_jitter,
                d.light_direction_deg,
                d.camera_position,
                d.camera_look_at,
                d.pixel_noise,
            ];
            if vals.iter().any(|v| !(v.is_finite() && *v >= 0.0)) {
                return Err(err(
                    "randomisation",
                    "all amplitudes must be finite and >= 0",
                ));
            }
            if d.colour_jitter > 1.0 || d.light_jitter > 1.0 {
                return Err(err("randomisation", "colour and light jitter must be <= 1"));
            }
        }
        let t = &self.task_params;
        if !(positive(t.lift_height)
            && positive(t.displacement_tolerance)
            && positive(t.place_xy_tolerance))
        {
            return Err(err("task_params", "thresholds must be > 0"));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_is_valid_and_round_trips() {
        let cfg = EnvConfig::default();
        cfg.validate().unwrap();
        let text = cfg.to_toml_string().unwrap();
        let back = EnvConfig::from_toml_str(&text).unwrap();
        assert_eq!(cfg, back);
    }

    #[test]
    fn all_scene_sizes_are_valid() {
        for task in [TaskKind::Pick, TaskKind::Place] {
            for (c, p) in SCENE_SIZES {
                EnvConfig::with_scene(task, TargetMode::Varying, c, p)
                    .validate()
                    .unwrap();
            }
        }
        let mut cfg = EnvConfig::with_scene(TaskKind::Pick, TargetMode::Varying, 5, 4);
        cfg.ood = OodMode::Distractors;
        cfg.validate().unwrap();
    }

    #[test]
    fn readme_config_parses() {
        let readme = include_str!("../README.md");
        let start = readme.find("```toml").unwrap() + 7;
        let end = start + readme[start..].find("```").unwrap();
        let cfg = EnvConfig::from_toml_str(&readme[start..end]).unwrap();
        assert_eq!(cfg.cubes, 3);
        assert_eq!(cfg.randomisation.unwrap().pixel_noise, 6.0);
    }

    #[test]
    fn partial_toml_takes_defaults() {
        let cfg = EnvConfig::from_toml_str("task = \"place\"\ncubes = 3\nplates = 2\n").unwrap();
        assert_eq!(cfg.task, TaskKind::Place);
        assert_eq!(cfg.cubes, 3);
        assert_eq!(cfg.width, 64);
    }

    #[test]
    fn bad_configs_are_named() {
        let e = EnvConfig::from_toml_str("cubes = 40\nplates = 10\n").unwrap_err();
        assert!(e.to_string().contains("cubes"), "{e}");
        let e = EnvConfig::from_toml_str("[palette]\ncubes = [\"red\", \"ultraviolet\"]\n")
            .unwrap_err();
        assert!(matches!(e, SimError::UnknownColour { .. }), "{e}");
        assert!(e.to_string().contains("ultraviolet"));
        let e = EnvConfig::from_toml_str("[cameras.base]\neye = [9.0, 0.0, 1.0]\n").unwrap_err();
        assert!(e.to_string().contains("outside the scene"), "{e}");
        let e = EnvConfig::from_toml_str(
            "cubes = 5\nplates = 4\n[objects]\nregion = { x = [0.4, 0.45], y = [0.0, 0.05] }\n",
        )
        .unwrap_err();
        assert!(e.to_string().contains("objects.region"), "{e}");
        let e = EnvConfig::from_toml_str("colour = 3\n").unwrap_err();
        assert!(matches!(e, SimError::ConfigParse { .. }), "{e}");
        let e = EnvConfig::from_toml_str("target = \"fixed\"\nfixed_target = 7\n").unwrap_err();
        assert!(e.to_string().contains("fixed_target"), "{e}");
    }
}
