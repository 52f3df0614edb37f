//! How an episode starts and how it is scored: the simulator's ground truth, or an operator at a
//! console.

use super::error::DeployError;

/// How an episode starts and how it is scored.
pub trait Scene {
    /// Sets up episode `seed` and returns the target's object class name (e.g. `cube_red`).
    ///
    /// # Errors
    /// [`DeployError::Scene`].
    fn reset(&mut self, seed: u64) -> Result<String, DeployError>;

    /// The outcome so far, from ground truth (simulator) or an operator.
    ///
    /// # Errors
    /// [`DeployError::Scene`].
    fn outcome(&mut self) -> Result<Outcome, DeployError>;

    /// The verdict on an episode that used all `steps` without [`Scene::outcome`] deciding
    /// (an operator judges a real episode here). By default a failure.
    ///
    /// # Errors
    /// [`DeployError::Scene`].
    fn verdict(&mut self, steps: usize) -> Result<Outcome, DeployError> {
        Ok(Outcome::Failed(format!("not solved within {steps} steps")))
    }
}

/// Where an episode stands.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Outcome {
    /// Not finished.
    Running,
    /// The task succeeded.
    Success,
    /// The task failed (e.g. another object was displaced), with the reason.
    Failed(String),
}

/// The simulated robot as a [`Scene`]: episodes from seeds, scored by the simulator's ground
/// truth (which the policy never sees).
#[derive(Debug, Clone)]
pub struct SimScene {
    robot: docir_robot::sim::SimRobot,
}

impl SimScene {
    /// Scores episodes of `robot`.
    pub fn new(robot: docir_robot::sim::SimRobot) -> Self {
        Self { robot }
    }

    /// The class name (`cube_red`, `plate_blue`, …) of object `index` of the current episode:
    /// its kind and the nearest palette colour, as the segmenter's sim classes are named.
    pub fn object_class(&self, index: usize) -> Option<String> {
        self.robot.with_env(|env| sim_object_class(env, index))
    }
}

/// The class name of object `index` of `env`'s current episode (see
/// [`SimScene::object_class`]); `None` for a distractor or no such object.
pub(super) fn sim_object_class(env: &docir_sim::SimEnv, index: usize) -> Option<String> {
    let palette = &env.config().palette;
    let o = env.state().objects.get(index)?;
    let (kind, names) = match o.kind {
        docir_sim::scene::ObjectKind::Cube => ("cube", &palette.cubes),
        docir_sim::scene::ObjectKind::Plate => ("plate", &palette.plates),
        docir_sim::scene::ObjectKind::Distractor => return None,
    };
    let name = palette.nearest_name(o.colour, names)?;
    Some(format!("{kind}_{name}"))
}

impl Scene for SimScene {
    fn reset(&mut self, seed: u64) -> Result<String, DeployError> {
        let obs = self
            .robot
            .reset(seed)
            .map_err(|e| DeployError::Scene(e.to_string()))?;
        self.object_class(obs.target)
            .ok_or_else(|| DeployError::Scene(format!("target object {} has no class", obs.target)))
    }

    fn outcome(&mut self) -> Result<Outcome, DeployError> {
        Ok(match self.robot.last_step() {
            Some(s) if s.info.success => Outcome::Success,
            Some(s) if s.info.displaced => Outcome::Failed("another object was displaced".into()),
            Some(s) if s.terminated || s.truncated => Outcome::Failed(format!(
                "episode ended after {} steps",
                s.info.elapsed_steps
            )),
            _ => Outcome::Running,
        })
    }
}

/// A real scene run by a person: before each episode they lay out the objects and press
/// Enter; after it they say whether it succeeded. Targets are named by the operator
/// (`fixed`) or drawn from the object classes by the episode seed, as in the paper's
/// protocol of random targets.
#[derive(Debug)]
pub struct OperatorScene<R, W> {
    input: R,
    output: W,
    targets: Vec<String>,
    fixed: Option<String>,
    current: Option<String>,
    episode: usize,
}

impl<R: std::io::BufRead, W: std::io::Write> OperatorScene<R, W> {
    /// A scene that asks on `output` and reads answers from `input` (stdin/stdout in the
    /// example). `targets` are the object classes to draw from; `fixed` names one for every
    /// episode.
    ///
    /// # Errors
    /// [`DeployError::UnknownTarget`] if `fixed` is not among `targets`, or `targets` is
    /// empty.
    pub fn new(
        input: R,
        output: W,
        targets: Vec<String>,
        fixed: Option<String>,
    ) -> Result<Self, DeployError> {
        let unknown = |t: &str| DeployError::UnknownTarget {
            target: t.to_string(),
            known: targets.join(", "),
        };
        if let Some(t) = &fixed {
            if !targets.contains(t) {
                return Err(unknown(t));
            }
        }
        if targets.is_empty() {
            return Err(unknown(fixed.as_deref().unwrap_or("(any)")));
        }
        Ok(Self {
            input,
            output,
            targets,
            fixed,
            current: None,
            episode: 0,
        })
    }

    fn say(&mut self, text: &str) -> Result<(), DeployError> {
        write!(self.output, "{text}")
            .and_then(|()| self.output.flush())
            .map_err(|e| DeployError::Scene(format!("operator console: {e}")))
    }

    fn ask(&mut self, question: &str) -> Result<String, DeployError> {
        self.say(question)?;
        let mut line = String::new();
        let n = self
            .input
            .read_line(&mut line)
            .map_err(|e| DeployError::Scene(format!("operator console: {e}")))?;
        if n == 0 {
            return Err(DeployError::Scene("operator console closed".into()));
        }
        Ok(line.trim().to_ascii_lowercase())
    }
}

impl<R: std::io::BufRead, W: std::io::Write> Scene for OperatorScene<R, W> {
    fn reset(&mut self, seed: u64) -> Result<String, DeployError> {
        let target = match &self.fixed {
            Some(t) => t.clone(),
            None => {
                // SplitMix64 of the seed: the same seed names the same target.
                let mut z = seed.wrapping_add(0x9e37_79b9_7f4a_7c15);
                z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
                z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
                z ^= z >> 31;
                self.targets[(z % self.targets.len() as u64) as usize].clone()
            }
        };
        self.episode += 1;
        let answer = self.ask(&format!(
            "\nepisode {} (seed {seed}): lay out the objects at random, target `{target}`; \
             Enter to start, q to quit: ",
            self.episode
        ))?;
        if answer == "q" || answer == "quit" {
            return Err(DeployError::Scene("the operator quit".into()));
        }
        self.current = Some(target.clone());
        Ok(target)
    }

    fn outcome(&mut self) -> Result<Outcome, DeployError> {
        // Nobody watches the loop step by step; the operator judges at the end.
        Ok(Outcome::Running)
    }

    fn verdict(&mut self, steps: usize) -> Result<Outcome, DeployError> {
        let target = self.current.clone().unwrap_or_default();
        loop {
            let answer = self.ask(&format!(
                "{steps} steps done: is `{target}` lifted in the gripper? [y/n]: "
            ))?;
            match answer.as_str() {
                "y" | "yes" => return Ok(Outcome::Success),
                "n" | "no" => return Ok(Outcome::Failed("the operator judged it failed".into())),
                _ => self.say("please answer y or n\n")?,
            }
        }
    }
}
