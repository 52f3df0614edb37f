//! Observations → network inputs.
//!
//! Every method is fed by `docir-mask`: one [`Disentangler`] per env and view set, rebuilt
//! when the episode's id map or objects of interest change, writes each view's groups
//! straight into a preallocated `u8` batch laid out `[N, views, groups, C, H, W]`. Images stay
//! `u8` until the network (4× less memory in the rollout storage than `f32`); the network
//! divides by 255.

use alloc::string::{String, ToString};
use alloc::vec::Vec;
use core::fmt;
use core::str::FromStr;

use candle_core::{Device, Tensor};
use docir_mask::{Disentangler, Grouping, IdMap, MaskOptions, UnknownIdPolicy};
use docir_sim::env::{Observation, Proprio, View};
use serde::{Deserialize, Serialize};

use crate::{PolicyError, Result};

/// The representation a policy sees.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// Robot | objects of interest | obstacles, per view (the paper's method).
    Docir,
    /// One masked image per object (robot separate) + a learned target-id embedding.
    Ocr,
    /// The raw RGB views + a learned target-id embedding.
    Flat,
    /// Robot + objects of interest | obstacles.
    AblationA,
    /// Robot + obstacles | objects of interest.
    AblationB,
    /// Robot | objects of interest + obstacles.
    AblationC,
    /// No images: the simulator's privileged state vector (de-risks task, reward and PPO).
    State,
}

impl Method {
    /// Every method, in the order of the paper's tables.
    pub const ALL: [Method; 7] = [
        Method::Docir,
        Method::Ocr,
        Method::Flat,
        Method::AblationA,
        Method::AblationB,
        Method::AblationC,
        Method::State,
    ];

    /// The command-line / config name (`docir`, `ocr`, `flat`, `ablation-a`, ..., `state`).
    pub const fn name(&self) -> &'static str {
        match self {
            Method::Docir => "docir",
            Method::Ocr => "ocr",
            Method::Flat => "flat",
            Method::AblationA => "ablation-a",
            Method::AblationB => "ablation-b",
            Method::AblationC => "ablation-c",
            Method::State => "state",
        }
    }

    /// The docir-mask grouping (`None` for [`Method::State`]).
    pub const fn grouping(&self, ocr_slots: usize) -> Option<Grouping> {
        match self {
            Method::Docir => Some(Grouping::Docir),
            Method::Ocr => Some(Grouping::Ocr { slots: ocr_slots }),
            Method::Flat => Some(Grouping::Flat),
            Method::AblationA => Some(Grouping::AblationA),
            Method::AblationB => Some(Grouping::AblationB),
            Method::AblationC => Some(Grouping::AblationC),
            Method::State => None,
        }
    }

    /// Whether the policy gets a learned embedding of the target's object index: the
    /// baselines have no other way to tell which object is of interest.
    pub const fn uses_target_embedding(&self) -> bool {
        matches!(self, Method::Ocr | Method::Flat)
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Method {
    type Err = PolicyError;

    fn from_str(s: &str) -> Result<Self> {
        Method::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| {
                PolicyError::Config(alloc::format!(
                    "unknown method {s:?} (expected one of docir, ocr, flat, ablation-a, ablation-b, ablation-c, state)"
                ))
            })
    }
}

/// Which camera's view of an observation the network reads (the robot's `Camera` trait is the
/// device; the simulator's `PinholeCamera` the rendering model).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CameraView {
    /// The fixed camera near the robot base.
    Base,
    /// The camera on the gripper.
    Wrist,
}

impl CameraView {
    fn view<'a>(&self, obs: &'a Observation) -> &'a View {
        match self {
            CameraView::Base => &obs.base,
            CameraView::Wrist => &obs.wrist,
        }
    }
}

/// Everything about the observation the network is built for; stored in every checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObsSpec {
    /// The representation.
    pub method: Method,
    /// The cameras, in network order.
    pub cameras: Vec<CameraView>,
    /// Image width (pixels).
    pub width: usize,
    /// Image height (pixels).
    pub height: usize,
    /// OCR object slots (≥ the scene's object count); ignored by the other methods.
    pub ocr_slots: usize,
    /// Size of the target-id embedding table (object indices `0..num_objects`).
    pub num_objects: usize,
    /// Length of the privileged state vector ([`Method::State`] only).
    pub state_dim: usize,
    /// Length of the proprioception vector.
    pub proprio_dim: usize,
    /// Treat segmentation ids missing from the id map as background instead of failing.
    pub lenient_ids: bool,
}

impl ObsSpec {
    /// A spec for `method` on a scene of `num_objects` objects at `width` × `height`.
    pub fn new(method: Method, width: usize, height: usize, num_objects: usize) -> Self {
        Self {
            method,
            cameras: alloc::vec![CameraView::Base, CameraView::Wrist],
            width,
            height,
            ocr_slots: num_objects,
            num_objects,
            state_dim: 0,
            proprio_dim: Proprio::DIM,
            lenient_ids: false,
        }
    }

    /// The docir-mask grouping, `None` without images.
    pub fn grouping(&self) -> Option<Grouping> {
        self.method.grouping(self.ocr_slots)
    }

    /// Number of camera views the network reads (0 for [`Method::State`]).
    pub fn views(&self) -> usize {
        if self.grouping().is_some() {
            self.cameras.len()
        } else {
            0
        }
    }

    /// Groups (masked images) per view.
    pub fn groups(&self) -> usize {
        self.grouping().map_or(0, |g| g.num_groups())
    }

    /// Channels per group image (4: masked RGB + mask; 3 for Flat).
    pub fn channels(&self) -> usize {
        self.grouping().map_or(0, |g| g.channels_per_group())
    }

    /// Image values per sample: views × groups × channels × height × width.
    pub fn image_len(&self) -> usize {
        self.views() * self.groups() * self.channels() * self.width * self.height
    }

    /// Checks the spec is usable.
    ///
    /// # Errors
    /// [`PolicyError::Config`] naming the field.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(PolicyError::Config(m));
        // Bounds first: nothing sized by the spec is allocated before they hold.
        use crate::limits::{at_most, MAX_IMAGE_SIDE, MAX_VIEWS, MAX_WIDTH};
        at_most("obs.width", self.width, MAX_IMAGE_SIDE)?;
        at_most("obs.height", self.height, MAX_IMAGE_SIDE)?;
        at_most(
            "number of views (obs.cameras)",
            self.cameras.len(),
            MAX_VIEWS,
        )?;
        at_most("obs.proprio_dim", self.proprio_dim, MAX_WIDTH)?;
        at_most("obs.state_dim", self.state_dim, MAX_WIDTH)?;
        at_most("obs.num_objects", self.num_objects, MAX_WIDTH)?;
        if self.method == Method::State {
            if self.state_dim == 0 {
                return bad("obs.state_dim must be > 0 for method state".to_string());
            }
        } else {
            if self.width == 0 || self.height == 0 {
                return bad(alloc::format!(
                    "obs image size {}x{} must be positive",
                    self.width,
                    self.height
                ));
            }
            if self.cameras.is_empty() {
                return bad("obs.cameras must name at least one camera".to_string());
            }
        }
        if self.method.uses_target_embedding() && self.num_objects == 0 {
            return bad("obs.num_objects must be > 0 for the target embedding".to_string());
        }
        if self.method == Method::Ocr
            && (self.ocr_slots == 0 || self.ocr_slots > docir_mask::MAX_OCR_SLOTS)
        {
            return bad(alloc::format!(
                "obs.ocr_slots = {} must be in 1..={}",
                self.ocr_slots,
                docir_mask::MAX_OCR_SLOTS
            ));
        }
        Ok(())
    }
}

/// A batch of observations in network layout, on the host.
#[derive(Debug, Clone, PartialEq)]
pub struct ObsBatch {
    /// Samples in the batch.
    pub n: usize,
    /// `[n, views, groups, C, H, W]` masked images, 0–255.
    pub images: Vec<u8>,
    /// `[n, proprio_dim]`.
    pub proprio: Vec<f32>,
    /// `[n]` target object index.
    pub target: Vec<u32>,
    /// `[n, state_dim]` privileged state ([`Method::State`] only, else empty).
    pub state: Vec<f32>,
}

impl ObsBatch {
    /// A zeroed batch of `n` samples for `spec`.
    pub fn zeros(spec: &ObsSpec, n: usize) -> Self {
        let state_dim = if spec.method == Method::State {
            spec.state_dim
        } else {
            0
        };
        Self {
            n,
            images: alloc::vec![0; n * spec.image_len()],
            proprio: alloc::vec![0.0; n * spec.proprio_dim],
            target: alloc::vec![0; n],
            state: alloc::vec![0.0; n * state_dim],
        }
    }

    /// Copies sample `src_row` of `src` into row `dst_row` of `self` (same spec).
    pub fn copy_row(&mut self, dst_row: usize, src: &ObsBatch, src_row: usize) {
        fn cp<T: Copy>(dst: &mut [T], src: &[T], n_dst: usize, n_src: usize, d: usize, s: usize) {
            let len = dst.len().checked_div(n_dst).unwrap_or(0);
            debug_assert_eq!(len, src.len().checked_div(n_src).unwrap_or(0));
            dst[d * len..(d + 1) * len].copy_from_slice(&src[s * len..(s + 1) * len]);
        }
        cp(
            &mut self.images,
            &src.images,
            self.n,
            src.n,
            dst_row,
            src_row,
        );
        cp(
            &mut self.proprio,
            &src.proprio,
            self.n,
            src.n,
            dst_row,
            src_row,
        );
        cp(
            &mut self.target,
            &src.target,
            self.n,
            src.n,
            dst_row,
            src_row,
        );
        cp(&mut self.state, &src.state, self.n, src.n, dst_row, src_row);
    }

    /// Gathers the rows `rows` of `self` into a new batch.
    pub fn gather(&self, rows: &[usize]) -> ObsBatch {
        // Appended row by row, never zeroed first: a minibatch's images are 12 MB.
        fn rows_of<T: Copy>(src: &[T], n: usize, rows: &[usize]) -> Vec<T> {
            let len = src.len().checked_div(n).unwrap_or(0);
            let mut out = Vec::with_capacity(rows.len() * len);
            for &r in rows {
                out.extend_from_slice(&src[r * len..(r + 1) * len]);
            }
            out
        }
        ObsBatch {
            n: rows.len(),
            images: rows_of(&self.images, self.n, rows),
            proprio: rows_of(&self.proprio, self.n, rows),
            target: rows_of(&self.target, self.n, rows),
            state: rows_of(&self.state, self.n, rows),
        }
    }

    /// The batch as network inputs on `device`: on the CPU the host buffers become the
    /// tensors' storage (no copy), elsewhere they are uploaded.
    ///
    /// # Errors
    /// Candle errors (out of device memory).
    pub fn into_tensors(self, spec: &ObsSpec, device: &Device) -> Result<ObsTensors> {
        let n = self.n;
        let images = if spec.views() > 0 {
            Some(Tensor::from_vec(
                self.images,
                (
                    n,
                    spec.views(),
                    spec.groups(),
                    spec.channels(),
                    spec.height,
                    spec.width,
                ),
                device,
            )?)
        } else {
            None
        };
        let proprio = Tensor::from_vec(self.proprio, (n, spec.proprio_dim), device)?;
        let target = if spec.method.uses_target_embedding() {
            Some(Tensor::from_vec(self.target, n, device)?)
        } else {
            None
        };
        let state = if spec.method == Method::State {
            Some(Tensor::from_vec(self.state, (n, spec.state_dim), device)?)
        } else {
            None
        };
        Ok(ObsTensors {
            images,
            proprio,
            target,
            state,
        })
    }

    /// Uploads the batch to `device` as network inputs (a copy; see
    /// [`ObsBatch::into_tensors`] to move the buffers instead).
    ///
    /// # Errors
    /// Candle errors (out of device memory).
    pub fn to_tensors(&self, spec: &ObsSpec, device: &Device) -> Result<ObsTensors> {
        self.clone().into_tensors(spec, device)
    }
}

/// View `view` of `u8 [N, views, groups, C, H, W]` images as the encoder's input:
/// `f32 [N·groups, C, H, W]` in `[0, 1]` (`x / 255`, bit for bit as
/// `to_dtype(F32)?.affine(1/255, 0)`).
///
/// On the CPU this is one pass straight from the batch: the narrow + copy, the conversion and
/// the scaling as candle's three ops cost 17 % of a training run (three passes over the
/// images and two f32 intermediates per view and minibatch). Elsewhere it is those ops.
///
/// # Errors
/// Images of another rank or dtype, a view out of range.
pub fn view_images_f32(images: &Tensor, view: usize) -> Result<Tensor> {
    let &[n, v, g, c, h, w] = images.dims() else {
        return Err(PolicyError::Config(alloc::format!(
            "images of shape {:?}, expected [N, views, groups, C, H, W]",
            images.dims()
        )));
    };
    if view >= v || images.dtype() != candle_core::DType::U8 {
        return Err(PolicyError::Config(alloc::format!(
            "view {view} of {v} views of {:?} images (expected u8)",
            images.dtype()
        )));
    }
    if !images.device().is_cpu() {
        return Ok(images
            .narrow(1, view, 1)?
            .reshape((n * g, c, h, w))?
            .to_dtype(candle_core::DType::F32)?
            .affine(1.0 / 255.0, 0.0)?);
    }
    Ok(images.apply_op1_no_bwd(&ViewToUnitF32 { view })?)
}

/// [`view_images_f32`]'s CPU op (the images are never a variable, so no backward).
struct ViewToUnitF32 {
    view: usize,
}

impl candle_core::CustomOp1 for ViewToUnitF32 {
    fn name(&self) -> &'static str {
        "view-to-unit-f32"
    }

    fn cpu_fwd(
        &self,
        storage: &candle_core::CpuStorage,
        layout: &candle_core::Layout,
    ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let candle_core::CpuStorage::U8(data) = storage else {
            candle_core::bail!("view-to-unit-f32: images must be u8");
        };
        let Some((start, end)) = layout.contiguous_offsets() else {
            candle_core::bail!("view-to-unit-f32: images must be contiguous");
        };
        let &[n, v, g, c, h, w] = layout.dims() else {
            candle_core::bail!("view-to-unit-f32: images must be [N, views, groups, C, H, W]");
        };
        let data = &data[start..end];
        let per_view = g * c * h * w;
        // The same constant and rounding as `affine(1/255, 0)`: x · f32(1/255).
        let scale = (1.0f64 / 255.0) as f32;
        let mut out = Vec::with_capacity(n * per_view);
        for i in 0..n {
            let off = (i * v + self.view) * per_view;
            out.extend(
                data[off..off + per_view]
                    .iter()
                    .map(|&x| f32::from(x) * scale),
            );
        }
        Ok((
            candle_core::CpuStorage::F32(out),
            candle_core::Shape::from((n * g, c, h, w)),
        ))
    }
}

/// Network inputs on a device.
#[derive(Debug, Clone)]
pub struct ObsTensors {
    /// `u8 [N, views, groups, C, H, W]`, `None` for [`Method::State`].
    pub images: Option<Tensor>,
    /// `f32 [N, proprio_dim]`.
    pub proprio: Tensor,
    /// `u32 [N]` target object index (OCR and Flat only).
    pub target: Option<Tensor>,
    /// `f32 [N, state_dim]` ([`Method::State`] only).
    pub state: Option<Tensor>,
}

struct Cached {
    map: IdMap,
    interest: Vec<usize>,
    disentangler: Disentangler,
}

/// Turns simulator observations into [`ObsBatch`] rows, keeping one compiled
/// [`Disentangler`] per env slot.
pub struct ObsEncoder {
    spec: ObsSpec,
    cache: Vec<Option<Cached>>,
}

impl fmt::Debug for ObsEncoder {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("ObsEncoder")
            .field("spec", &self.spec)
            .field("slots", &self.cache.len())
            .finish()
    }
}

impl ObsEncoder {
    /// An encoder for `spec` (validated).
    ///
    /// # Errors
    /// As [`ObsSpec::validate`].
    pub fn new(spec: ObsSpec) -> Result<Self> {
        spec.validate()?;
        Ok(Self {
            spec,
            cache: Vec::new(),
        })
    }

    /// The spec.
    pub fn spec(&self) -> &ObsSpec {
        &self.spec
    }

    /// Writes `obs` into row `row` of `batch`, using (and updating) the disentangler cached
    /// for `slot` (an env index: each env keeps its own, rebuilt when its episode changes).
    ///
    /// # Errors
    /// [`PolicyError::ObsMismatch`] when sizes disagree with the spec, [`PolicyError::Mask`]
    /// when the id map, target or segmentation is invalid.
    pub fn write(
        &mut self,
        slot: usize,
        obs: &Observation,
        batch: &mut ObsBatch,
        row: usize,
    ) -> Result<()> {
        let spec = &self.spec;
        let mismatch = |what: String| PolicyError::ObsMismatch { env: slot, what };
        if row >= batch.n {
            return Err(mismatch(alloc::format!(
                "row {row} outside a batch of {}",
                batch.n
            )));
        }
        // Proprioception.
        let p = spec.proprio_dim;
        if p != Proprio::DIM {
            return Err(mismatch(alloc::format!(
                "proprio_dim {p} but the simulator writes {}",
                Proprio::DIM
            )));
        }
        obs.proprio
            .write_to(&mut batch.proprio[row * p..(row + 1) * p]);
        // Target id.
        if spec.method.uses_target_embedding() && obs.target >= spec.num_objects {
            return Err(mismatch(alloc::format!(
                "target object {} but the embedding knows {} objects",
                obs.target,
                spec.num_objects
            )));
        }
        batch.target[row] = obs.target as u32;
        // Privileged state.
        if spec.method == Method::State {
            let s = spec.state_dim;
            let state = obs.state.as_deref().ok_or_else(|| {
                mismatch("no privileged state (nothing measured it): a state policy cannot read this observation".into())
            })?;
            if state.len() != s {
                return Err(mismatch(alloc::format!(
                    "state has {} values, expected {s}",
                    state.len()
                )));
            }
            batch.state[row * s..(row + 1) * s].copy_from_slice(state);
        }
        // Images.
        let Some(grouping) = spec.grouping() else {
            return Ok(());
        };
        if self.cache.len() <= slot {
            self.cache.resize_with(slot + 1, || None);
        }
        let interest: &[usize] = if obs.interest.is_empty() {
            core::slice::from_ref(&obs.target)
        } else {
            &obs.interest
        };
        let stale = match &self.cache[slot] {
            Some(c) => c.map != obs.id_map || c.interest != interest,
            None => true,
        };
        if stale {
            let options = MaskOptions {
                unknown: if spec.lenient_ids {
                    UnknownIdPolicy::Lenient
                } else {
                    UnknownIdPolicy::Strict
                },
                ..MaskOptions::default()
            };
            let disentangler = Disentangler::new(&obs.id_map, grouping, interest, options)
                .map_err(|source| PolicyError::Mask { env: slot, source })?;
            self.cache[slot] = Some(Cached {
                map: obs.id_map.clone(),
                interest: interest.to_vec(),
                disentangler,
            });
        }
        let Some(cached) = &self.cache[slot] else {
            return Ok(());
        };
        let (w, h) = (spec.width, spec.height);
        let per_view = grouping.output_len(w, h);
        let len = spec.image_len();
        let out = &mut batch.images[row * len..(row + 1) * len];
        for (v, cam) in spec.cameras.iter().enumerate() {
            let view = cam.view(obs);
            if view.width != w || view.height != h {
                return Err(mismatch(alloc::format!(
                    "{cam:?} view is {}x{}, the network expects {w}x{h}",
                    view.width,
                    view.height
                )));
            }
            cached
                .disentangler
                .apply_u8(
                    &view.rgb,
                    &view.seg,
                    w,
                    h,
                    &mut out[v * per_view..(v + 1) * per_view],
                )
                .map_err(|source| PolicyError::Mask { env: slot, source })?;
        }
        Ok(())
    }

    /// Encodes one observation per env (`obs[i]` for env slot `i`) into `batch`.
    ///
    /// # Errors
    /// As [`ObsEncoder::write`].
    pub fn write_all(&mut self, obs: &[Observation], batch: &mut ObsBatch) -> Result<()> {
        for (i, o) in obs.iter().enumerate() {
            self.write(i, o, batch, i)?;
        }
        Ok(())
    }

    /// A new batch holding one observation per env.
    ///
    /// # Errors
    /// As [`ObsEncoder::write`].
    pub fn encode(&mut self, obs: &[Observation]) -> Result<ObsBatch> {
        let mut batch = ObsBatch::zeros(&self.spec, obs.len());
        self.write_all(obs, &mut batch)?;
        Ok(batch)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;

    #[test]
    fn a_view_converts_as_candles_ops_do_bit_for_bit() {
        let dims = (3usize, 2usize, 3usize, 4usize, 5usize, 6usize);
        let len = dims.0 * dims.1 * dims.2 * dims.3 * dims.4 * dims.5;
        let data: Vec<u8> = (0..len).map(|i| (i * 37 % 256) as u8).collect();
        let images = Tensor::from_vec(data, dims, &Device::Cpu).unwrap();
        for view in 0..2 {
            let ours = view_images_f32(&images, view).unwrap();
            let theirs = images
                .narrow(1, view, 1)
                .unwrap()
                .reshape((9, 4, 5, 6))
                .unwrap()
                .to_dtype(DType::F32)
                .unwrap()
                .affine(1.0 / 255.0, 0.0)
                .unwrap();
            assert_eq!(ours.dims(), theirs.dims());
            let (a, b) = (
                ours.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                theirs.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            );
            assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()));
        }
        assert!(view_images_f32(&images, 2).is_err());
        let f = images.to_dtype(DType::F32).unwrap();
        assert!(view_images_f32(&f, 0).is_err());
        assert!(view_images_f32(&images.flatten_all().unwrap(), 0).is_err());
    }
}
