//! The MuJoCo twin of the rig (`twin/`) as a [`Scene`]: each episode's layout is the one the
//! training simulator samples for that seed, sent to the twin, and the twin's judge decides
//! the outcome by the task's definition. Nothing of the twin's world comes back but the
//! judge's verdict; the policy sees it only through the cameras and the drivers.

use super::error::DeployError;
use super::scene::sim_object_class;
use super::scene::Outcome;
use super::scene::Scene;
use docir_sim::scene::ObjectKind;
use docir_sim::scene::Shape;
use docir_sim::Env as _;
use docir_sim::EnvConfig;
use docir_sim::SimEnv;
use serde::Deserialize;
use serde_json::json;

/// Nominal masses sent with the layout (the training simulator is kinematic and has none):
/// a 4 cm wooden cube, a thin plastic plate. The twin's config may override them.
const CUBE_MASS_KG: f64 = 0.045;
const PLATE_MASS_KG: f64 = 0.1;

/// The judge's answer (`GET /judge`).
#[derive(Debug, Clone, Deserialize)]
pub struct Judgement {
    /// `running`, `success` or `failed`.
    pub outcome: String,
    /// Why, in words.
    #[serde(default)]
    pub why: String,
    /// The target is between both finger pads.
    #[serde(default)]
    pub grasped: bool,
    /// Height of the target above where it was laid, m.
    #[serde(default)]
    pub target_lift_m: f64,
    /// Other objects moved more than the tolerance.
    #[serde(default)]
    pub displaced: Vec<String>,
}

/// Episodes laid out on the twin and judged by it.
#[derive(Debug)]
pub struct TwinScene {
    url: String,
    agent: ureq::Agent,
    env: SimEnv,
    last: Option<Judgement>,
}

impl TwinScene {
    /// A scene on the twin's control server at `url` (e.g. `http://127.0.0.1:8780`), laid
    /// out as `cfg` (the policy's training scene) samples each seed.
    ///
    /// # Errors
    /// [`DeployError::Scene`] when the config makes no simulator or the twin does not answer
    /// `GET /health`.
    pub fn connect(url: &str, cfg: EnvConfig) -> Result<Self, DeployError> {
        let mut env = SimEnv::new(cfg).map_err(|e| DeployError::Scene(e.to_string()))?;
        // Only the layout is used: no frames.
        env.set_render(false);
        let agent: ureq::Agent = ureq::Agent::config_builder()
            .timeout_global(Some(core::time::Duration::from_secs(10)))
            .http_status_as_error(false)
            .build()
            .into();
        let scene = Self {
            url: url.trim_end_matches('/').to_string(),
            agent,
            env,
            last: None,
        };
        scene.get("/health")?;
        Ok(scene)
    }

    /// The judge's last answer.
    pub fn last_judgement(&self) -> Option<&Judgement> {
        self.last.as_ref()
    }

    fn err(&self, path: &str, message: impl core::fmt::Display) -> DeployError {
        DeployError::Scene(format!("twin {}{path}: {message}", self.url))
    }

    fn answer(
        &self,
        path: &str,
        r: Result<ureq::http::Response<ureq::Body>, ureq::Error>,
    ) -> Result<serde_json::Value, DeployError> {
        let mut resp = r.map_err(|e| self.err(path, e))?;
        let status = resp.status().as_u16();
        let text = resp
            .body_mut()
            .read_to_string()
            .map_err(|e| self.err(path, e))?;
        if status != 200 {
            return Err(self.err(path, format!("HTTP {status}: {}", text.trim())));
        }
        serde_json::from_str(&text).map_err(|e| self.err(path, format!("{e}: {text}")))
    }

    fn get(&self, path: &str) -> Result<serde_json::Value, DeployError> {
        let r = self.agent.get(format!("{}{path}", self.url)).call();
        self.answer(path, r)
    }

    /// The layout of episode `seed` as the twin's `POST /scene` takes it, and the target's
    /// class name.
    pub fn layout(&mut self, seed: u64) -> Result<(serde_json::Value, String), DeployError> {
        let obs = self
            .env
            .reset(seed)
            .map_err(|e| DeployError::Scene(e.to_string()))?;
        let target = sim_object_class(&self.env, obs.target).ok_or_else(|| {
            DeployError::Scene(format!("target object {} has no class", obs.target))
        })?;
        let mut objects = Vec::new();
        for (i, o) in self.env.state().objects.iter().enumerate() {
            let class = sim_object_class(&self.env, i);
            let rgb = o.colour.map(|c| f64::from(c) / 255.0);
            let mut v = json!({
                "name": format!("object{i}"),
                "class": class,
                "pos": o.pos,
                "yaw": o.yaw,
                "rgb": rgb,
            });
            match (o.kind, o.shape) {
                (ObjectKind::Cube, Shape::Cube { half }) => {
                    v["kind"] = json!("cube");
                    v["half_extents"] = json!([half, half, half]);
                    v["mass"] = json!(CUBE_MASS_KG);
                }
                (
                    ObjectKind::Plate,
                    Shape::Cylinder {
                        radius,
                        half_height,
                    },
                ) => {
                    v["kind"] = json!("plate");
                    v["radius"] = json!(radius);
                    v["half_height"] = json!(half_height);
                    v["mass"] = json!(PLATE_MASS_KG);
                }
                (kind, shape) => {
                    return Err(DeployError::Scene(format!(
                        "object {i} ({kind:?}, {shape:?}) has no counterpart on the twin"
                    )))
                }
            }
            objects.push(v);
        }
        let task = &self.env.config().task_params;
        let body = json!({
            "seed": seed,
            "task": "pick",
            "target": format!("object{}", obs.target),
            "lift_height_m": task.lift_height,
            "displace_tol_m": task.displacement_tolerance,
            "objects": objects,
        });
        Ok((body, target))
    }

    /// Asks the judge.
    ///
    /// # Errors
    /// [`DeployError::Scene`]: no answer, or one that is not a judgement.
    pub fn judge(&mut self) -> Result<Judgement, DeployError> {
        let v = self.get("/judge")?;
        let j: Judgement = serde_json::from_value(v).map_err(|e| self.err("/judge", e))?;
        self.last = Some(j.clone());
        Ok(j)
    }
}

impl Scene for TwinScene {
    fn reset(&mut self, seed: u64) -> Result<String, DeployError> {
        let (body, target) = self.layout(seed)?;
        let r = self
            .agent
            .post(format!("{}/scene", self.url))
            .send_json(&body);
        self.answer("/scene", r)?;
        self.last = None;
        Ok(target)
    }

    fn outcome(&mut self) -> Result<Outcome, DeployError> {
        let j = self.judge()?;
        Ok(match j.outcome.as_str() {
            "success" => Outcome::Success,
            "failed" => Outcome::Failed(format!("the twin's judge: {}", j.why)),
            "running" => Outcome::Running,
            other => return Err(self.err("/judge", format!("unknown outcome {other:?}"))),
        })
    }

    fn verdict(&mut self, steps: usize) -> Result<Outcome, DeployError> {
        Ok(match self.outcome()? {
            Outcome::Running => Outcome::Failed(format!(
                "not solved within {steps} steps (the twin's judge: {})",
                self.last.as_ref().map_or("", |j| j.why.as_str())
            )),
            o => o,
        })
    }
}
