//! The MuJoCo twin of the rig (`twin/`) as a [`Scene`]: each episode's layout is the one the
//! training simulator samples for that seed, sent to the twin, and the twin's judge decides
//! the outcome by the task's definition. Nothing of the twin's world comes back but the
//! judge's verdict; the policy sees it only through the cameras and the drivers.

use super::error::DeployError;
use super::perception::Perception;
use super::perception::Segmented;
use super::scene::sim_object_class;
use super::scene::Outcome;
use super::scene::Scene;
use docir_robot::ErrorKind;
use docir_sim::scene::ObjectKind;
use docir_sim::scene::Shape;
use docir_sim::Env as _;
use docir_sim::EnvConfig;
use docir_sim::SimEnv;
use serde::Deserialize;
use serde_json::json;
use std::sync::Arc;
use std::sync::Mutex;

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
    /// The classes of the laid-out objects, in the order the twin numbers them (shared with
    /// [`TwinMasks`]).
    classes: Arc<Mutex<Vec<Option<String>>>>,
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
            classes: Arc::default(),
        };
        scene.get("/health")?;
        Ok(scene)
    }

    /// The twin's own segmentation of the views whose snapshot URLs are `views` (`…/camera/
    /// {view}/snapshot.jpg`, read from the same camera server's `seg.png`): the upper bound a
    /// segmenter can reach on the twin, as the simulator's true masks are in simulation.
    ///
    /// # Errors
    /// [`DeployError::Scene`] for a URL that is not a twin snapshot URL.
    pub fn true_masks(&self, views: [&str; 2]) -> Result<TwinMasks, DeployError> {
        let seg = |u: &str| -> Result<String, DeployError> {
            let (dir, file) = u.rsplit_once('/').unwrap_or(("", u));
            if !file.starts_with("snapshot.") {
                return Err(DeployError::Scene(format!(
                    "{u}: the twin's true masks need its snapshot URLs (…/camera/VIEW/snapshot.jpg)"
                )));
            }
            Ok(format!("{dir}/seg.png"))
        };
        Ok(TwinMasks {
            agent: self.agent.clone(),
            urls: [seg(views[0])?, seg(views[1])?],
            classes: Arc::clone(&self.classes),
        })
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
        let mut classes = Vec::new();
        for (i, o) in self.env.state().objects.iter().enumerate() {
            let class = sim_object_class(&self.env, i);
            classes.push(class.clone());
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
        *self.classes.lock().unwrap_or_else(|p| p.into_inner()) = classes;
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

/// Label of the first object in the twin's `seg.png` (object `i` is `OBJECT_LABEL + i`).
const OBJECT_LABEL: u16 = 10;
/// The twin's label of the room (walls, window, lamp) and the id it is mapped to.
const ROOM_LABEL: u16 = u16::MAX;
const ROOM_ID: u16 = 3;

/// The twin's segmentation render as a [`Perception`] (its labels: 0 background, 1 table,
/// 2 robot, `10 + i` object `i`, 65535 the room), fetched for each step's views.
#[derive(Debug)]
pub struct TwinMasks {
    agent: ureq::Agent,
    urls: [String; 2],
    classes: Arc<Mutex<Vec<Option<String>>>>,
}

impl TwinMasks {
    fn fetch(
        &self,
        view: &'static str,
        url: &str,
        width: usize,
        height: usize,
    ) -> Result<Vec<u16>, DeployError> {
        let err = |m: String| DeployError::Scene(format!("twin {url}: {m}"));
        // The segmentation comes from the camera server: losing it is losing the camera.
        let mut resp = self.agent.get(url).call().map_err(|e| {
            let kind = match &e {
                ureq::Error::Timeout(_) => ErrorKind::Timeout,
                ureq::Error::Io(_) | ureq::Error::ConnectionFailed => ErrorKind::Disconnected,
                _ => ErrorKind::Protocol,
            };
            DeployError::Camera {
                view,
                kind,
                message: format!("{url}: {e}"),
            }
        })?;
        let status = resp.status().as_u16();
        let body = resp
            .body_mut()
            .read_to_vec()
            .map_err(|e| err(e.to_string()))?;
        if status != 200 {
            return Err(err(format!(
                "HTTP {status}: {}",
                String::from_utf8_lossy(&body).trim()
            )));
        }
        let img = image::load_from_memory_with_format(&body, image::ImageFormat::Png)
            .map_err(|e| err(e.to_string()))?;
        let img = match img {
            image::DynamicImage::ImageLuma16(i) => i,
            other => return Err(err(format!("a {:?} PNG, not 16-bit labels", other.color()))),
        };
        if (img.width() as usize, img.height() as usize) != (width, height) {
            return Err(DeployError::FrameSize {
                view: "twin segmentation",
                got: (img.width() as usize, img.height() as usize),
                expected: (width, height),
            });
        }
        // The room's label is past docir-mask's id range: it is background to the policy.
        let mut seg = img.into_raw();
        for l in &mut seg {
            if *l == ROOM_LABEL {
                *l = ROOM_ID;
            }
        }
        Ok(seg)
    }
}

impl Perception for TwinMasks {
    fn segment(&mut self, views: [&docir_sim::View; 2]) -> Result<[Segmented; 2], DeployError> {
        let n = self.classes.lock().unwrap_or_else(|p| p.into_inner()).len();
        let objects: Vec<u16> = (0..n as u16).map(|i| OBJECT_LABEL + i).collect();
        let id_map = docir_mask::IdMap::from_parts(&[0, ROOM_ID], &[1], &[2], &objects)
            .map_err(|e| DeployError::Scene(format!("twin labels: {e}")))?;
        let [b, w] = views;
        Ok([
            Segmented {
                seg: self.fetch("base", &self.urls[0], b.width, b.height)?,
                id_map: id_map.clone(),
            },
            Segmented {
                seg: self.fetch("wrist", &self.urls[1], w.width, w.height)?,
                id_map,
            },
        ])
    }

    fn target_index(&self, target: &str) -> Result<usize, DeployError> {
        let classes = self.classes.lock().unwrap_or_else(|p| p.into_inner());
        classes
            .iter()
            .position(|c| c.as_deref() == Some(target))
            .ok_or_else(|| DeployError::UnknownTarget {
                target: target.to_string(),
                known: classes
                    .iter()
                    .flatten()
                    .cloned()
                    .collect::<Vec<_>>()
                    .join(", "),
            })
    }
}
