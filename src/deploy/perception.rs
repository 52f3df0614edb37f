//! RGB to segmentation ids: the learned segmenters, or the simulator's true masks.

use super::error::DeployError;
use docir_mask::IdMap;
use docir_segment::Segmenter;
use docir_sim::View;
use std::path::Path;

/// One view's segmentation in the form `docir-mask` consumes.
#[derive(Debug, Clone, PartialEq)]
pub struct Segmented {
    /// Ids, one per pixel, row-major.
    pub seg: Vec<u16>,
    /// What the ids are.
    pub id_map: IdMap,
}

/// Turns the two views' RGB into segmentation ids.
pub trait Perception {
    /// Segments `[base, wrist]`.
    ///
    /// # Errors
    /// Whatever the segmenter can get wrong.
    fn segment(&mut self, views: [&View; 2]) -> Result<[Segmented; 2], DeployError>;

    /// The object index (into the returned id map's objects) of the object class `target`.
    ///
    /// # Errors
    /// [`DeployError::UnknownTarget`].
    fn target_index(&self, target: &str) -> Result<usize, DeployError>;
}

/// Masks from trained [`Segmenter`]s: one per camera (their views differ too much for one
/// model of deployable size), or one shared by both views, batched.
#[derive(Debug)]
pub struct LearnedMasks {
    base: Segmenter,
    wrist: Option<Segmenter>,
    parallel: bool,
}

impl LearnedMasks {
    /// One segmenter for both views.
    pub fn shared(segmenter: Segmenter) -> Self {
        Self {
            base: segmenter,
            wrist: None,
            parallel: true,
        }
    }

    /// A segmenter per view. Their class lists must agree (the target is named once, and
    /// the observation carries one id map).
    ///
    /// # Errors
    /// [`DeployError::ClassMismatch`] naming the first class that differs.
    pub fn per_view(base: Segmenter, wrist: Segmenter) -> Result<Self, DeployError> {
        let (b, w) = (&base.classes().class, &wrist.classes().class);
        let differ = |detail: String| DeployError::ClassMismatch {
            view: "wrist",
            detail,
        };
        if b.len() != w.len() {
            return Err(differ(format!("{} classes, not {}", w.len(), b.len())));
        }
        for (i, (x, y)) in b.iter().zip(w).enumerate() {
            if x.name != y.name || x.kind != y.kind {
                return Err(differ(format!(
                    "class {i} is `{}` ({:?}), not `{}` ({:?})",
                    y.name, y.kind, x.name, x.kind
                )));
            }
        }
        Ok(Self {
            base,
            wrist: Some(wrist),
            parallel: true,
        })
    }

    /// Loads `dir/base` and `dir/wrist` if both exist, else one checkpoint in `dir`.
    ///
    /// # Errors
    /// As [`Segmenter::load`].
    pub fn load(dir: &Path, device: &candle_core::Device) -> Result<Self, DeployError> {
        let (b, w) = (dir.join("base"), dir.join("wrist"));
        if b.is_dir() && w.is_dir() {
            Self::per_view(Segmenter::load(&b, device)?, Segmenter::load(&w, device)?)
        } else {
            Ok(Self::shared(Segmenter::load(dir, device)?))
        }
    }

    /// Segment the two views on two threads (default), or one after the other (one batch of
    /// two when one model serves both views). The small models each leave most of a core
    /// idle in their many small kernels; side by side they take little more than one of
    /// them.
    pub fn set_parallel(&mut self, parallel: bool) {
        self.parallel = parallel;
    }

    /// Runs the segmenters' ViT products in bf16 where the CPU can (AMX tiles or AVX-512 BF16)
    /// ([`Segmenter::set_bf16_products`]); returns whether they will. Off by default.
    pub fn set_bf16_products(&mut self, on: bool) -> bool {
        let active = self.base.set_bf16_products(on);
        if let Some(w) = &mut self.wrist {
            w.set_bf16_products(on);
        }
        active
    }

    /// The base view's segmenter (its class list names targets).
    pub fn segmenter(&self) -> &Segmenter {
        &self.base
    }

    /// The object class names, in object-index order.
    pub fn object_classes(&self) -> Vec<String> {
        self.base
            .classes()
            .class
            .iter()
            .filter(|c| c.kind == docir_segment::ClassKind::Object)
            .map(|c| c.name.clone())
            .collect()
    }
}

/// The object class `name` stands for among `classes`: the class itself, or the one class
/// ending in `_name` (a colour: `red` → `cube_red`), cubes first since Pick targets cubes.
///
/// # Errors
/// [`DeployError::UnknownTarget`] listing the classes when nothing or several match.
pub fn resolve_target(classes: &[String], name: &str) -> Result<String, DeployError> {
    let name = name.trim().to_ascii_lowercase();
    if let Some(c) = classes.iter().find(|c| **c == name) {
        return Ok(c.clone());
    }
    let suffix = format!("_{name}");
    let matches: Vec<&String> = classes.iter().filter(|c| c.ends_with(&suffix)).collect();
    let cubes: Vec<&String> = matches
        .iter()
        .copied()
        .filter(|c| c.starts_with("cube_"))
        .collect();
    match (cubes.as_slice(), matches.as_slice()) {
        ([one], _) | ([], [one]) => Ok((*one).clone()),
        _ => Err(DeployError::UnknownTarget {
            target: name,
            known: classes.join(", "),
        }),
    }
}

/// Both views' ids must mean the same: the observation reads them through one id map.
pub(super) fn same_ids(views: [Segmented; 2]) -> Result<[Segmented; 2], DeployError> {
    if views[0].id_map != views[1].id_map {
        return Err(DeployError::ClassMismatch {
            view: "wrist",
            detail: "its segmentation ids map to other classes than the base view's".into(),
        });
    }
    Ok(views)
}

pub(super) fn segmented(s: docir_segment::Segmentation) -> Segmented {
    Segmented {
        seg: s.ids,
        id_map: s.id_map,
    }
}

impl Perception for LearnedMasks {
    fn segment(&mut self, views: [&View; 2]) -> Result<[Segmented; 2], DeployError> {
        let [b, w] = views;
        match &self.wrist {
            // One model for both views (the paper's) also runs a view per thread: as one
            // batch of two on one thread it took 1.6× as long for ViT-S/14 (bf16 step p50
            // 48–50 against 28–33 ms), and on two threads each of its products, norms and
            // heads became a hand-off to the pool (p50 45–60 ms).
            wrist if self.parallel => {
                let base = &self.base;
                let wrist = wrist.as_ref().unwrap_or(base);
                let (sb, sw) = std::thread::scope(|s| {
                    let h = s.spawn(|| wrist.segment(&w.rgb, w.width, w.height));
                    (base.segment(&b.rgb, b.width, b.height), h.join())
                });
                let sw = sw.map_err(|_| {
                    DeployError::Scene("the wrist segmentation thread panicked".into())
                })?;
                same_ids([segmented(sb?), segmented(sw?)])
            }
            Some(wrist) => same_ids([
                segmented(self.base.segment(&b.rgb, b.width, b.height)?),
                segmented(wrist.segment(&w.rgb, w.width, w.height)?),
            ]),
            None => {
                let frames = [
                    (b.rgb.as_slice(), b.width, b.height),
                    (w.rgb.as_slice(), w.width, w.height),
                ];
                let mut out = self.base.segment_batch(&frames)?.into_iter().map(segmented);
                match (out.next(), out.next()) {
                    (Some(x), Some(y)) => Ok([x, y]),
                    _ => Err(DeployError::Scene(
                        "segmenter returned too few frames".into(),
                    )),
                }
            }
        }
    }

    fn target_index(&self, target: &str) -> Result<usize, DeployError> {
        let classes = self.base.classes();
        classes
            .object_index(target)
            .ok_or_else(|| DeployError::UnknownTarget {
                target: target.to_string(),
                known: classes
                    .class
                    .iter()
                    .filter(|c| c.kind == docir_segment::ClassKind::Object)
                    .map(|c| c.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", "),
            })
    }
}

/// The simulator's own segmentation of the latest frames (the "true masks" of the paper's
/// sim/real comparison).
#[derive(Debug, Clone)]
pub struct TrueMasks {
    robot: docir_robot::sim::SimRobot,
}

impl TrueMasks {
    /// True masks of `robot`'s simulator.
    pub fn new(robot: docir_robot::sim::SimRobot) -> Self {
        Self { robot }
    }
}

impl Perception for TrueMasks {
    fn segment(&mut self, views: [&View; 2]) -> Result<[Segmented; 2], DeployError> {
        let obs = self.robot.observation();
        let [b, w] = views;
        for (truth, got) in [(&obs.base, b), (&obs.wrist, w)] {
            if (truth.width, truth.height) != (got.width, got.height) {
                return Err(DeployError::FrameSize {
                    view: "simulated",
                    got: (got.width, got.height),
                    expected: (truth.width, truth.height),
                });
            }
        }
        Ok([
            Segmented {
                seg: obs.base.seg,
                id_map: obs.id_map.clone(),
            },
            Segmented {
                seg: obs.wrist.seg,
                id_map: obs.id_map,
            },
        ])
    }

    /// The object of the current episode whose class is `target` (what the scene named).
    fn target_index(&self, target: &str) -> Result<usize, DeployError> {
        self.robot.with_env(|env| {
            let n = env.state().objects.len();
            let classes: Vec<Option<String>> = (0..n)
                .map(|i| super::scene::sim_object_class(env, i))
                .collect();
            classes
                .iter()
                .position(|c| c.as_deref() == Some(target))
                .ok_or_else(|| DeployError::UnknownTarget {
                    target: target.to_string(),
                    known: classes.into_iter().flatten().collect::<Vec<_>>().join(", "),
                })
        })
    }
}
