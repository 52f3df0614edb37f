//! Global gradient-norm clipping and a fused AdamW with exportable state.
//!
//! candle-nn has no gradient clipping, and its `AdamW` runs about ten tensor ops (each a
//! fresh allocation) per variable and keeps its moments private. Here, on CPU f32, the norm
//! is one read of every gradient and the AdamW step is one in-place pass per variable over
//! (parameter, gradient, first moment, second moment), split across the rayon pool for large
//! tensors. On other devices the same update runs as candle tensor ops.
//!
//! The update is PyTorch's `Adam`/`AdamW`: `m ← β1 m + (1-β1) g`, `v ← β2 v + (1-β2) g²`,
//! `p ← p (1 - lr·wd) - lr/(1-β1ᵗ) · m / (√v / √(1-β2ᵗ) + ε)` with `g` the gradient times the
//! clipping factor. Weight decay defaults to 0 (PyTorch's `Adam`).

use alloc::string::String;
use alloc::vec::Vec;
use core::cell::RefCell;

use candle_core::backprop::GradStore;
use candle_core::{bail, CpuStorage, DType, InplaceOp2, Layout, Result, Storage, Tensor, Var};
use rayon::prelude::*;

/// AdamW hyperparameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamWConfig {
    /// Learning rate.
    pub lr: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator epsilon (ManiSkill and CleanRL use 1e-5).
    pub eps: f64,
    /// Decoupled weight decay (0: PyTorch `Adam`).
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    /// lr 3e-4, betas (0.9, 0.999), eps 1e-5, no weight decay (ManiSkill `ppo_rgb`).
    fn default() -> Self {
        Self {
            lr: 3e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-5,
            weight_decay: 0.0,
        }
    }
}

/// Moments of one variable: host vectors for the fused CPU path, tensors elsewhere.
#[derive(Debug)]
enum Moments {
    Host(Vec<f32>, Vec<f32>),
    Device(Tensor, Tensor),
}

/// AdamW over a fixed, named list of variables.
#[derive(Debug)]
pub struct AdamW {
    cfg: AdamWConfig,
    vars: Vec<(String, Var)>,
    moments: Vec<Moments>,
    t: u64,
}

fn fused_ok(t: &Tensor) -> bool {
    t.device().is_cpu() && t.dtype() == DType::F32
}

impl AdamW {
    /// An optimiser for `vars` (name, variable) with zero moments.
    pub fn new(vars: Vec<(String, Var)>, cfg: AdamWConfig) -> Result<Self> {
        let moments = vars
            .iter()
            .map(|(_, v)| {
                Ok(if fused_ok(v) {
                    Moments::Host(vec![0.0; v.elem_count()], vec![0.0; v.elem_count()])
                } else {
                    Moments::Device(v.zeros_like()?, v.zeros_like()?)
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cfg,
            vars,
            moments,
            t: 0,
        })
    }

    /// The hyperparameters.
    pub fn config(&self) -> &AdamWConfig {
        &self.cfg
    }

    /// Sets the learning rate (for annealing).
    pub fn set_learning_rate(&mut self, lr: f64) {
        self.cfg.lr = lr;
    }

    /// Steps taken so far (the bias-correction counter).
    pub fn steps(&self) -> u64 {
        self.t
    }

    /// The variables, in the order given to [`AdamW::new`].
    pub fn vars(&self) -> &[(String, Var)] {
        &self.vars
    }

    /// One update with every gradient multiplied by `grad_scale` (the clipping factor from
    /// [`clip_scale`]). Variables without a gradient are left alone.
    pub fn step(&mut self, grads: &GradStore, grad_scale: f64) -> Result<()> {
        self.t += 1;
        let c = self.cfg;
        let t = i32::try_from(self.t).unwrap_or(i32::MAX);
        let bc1 = 1.0 - c.beta1.powi(t);
        let bc2 = 1.0 - c.beta2.powi(t);
        let hp = StepParams {
            scale: grad_scale as f32,
            beta1: c.beta1 as f32,
            beta2: c.beta2 as f32,
            step_size: (c.lr / bc1) as f32,
            inv_sqrt_bc2: (1.0 / bc2.sqrt()) as f32,
            eps: c.eps as f32,
            decay: (1.0 - c.lr * c.weight_decay) as f32,
        };
        for ((name, var), mom) in self.vars.iter().zip(&mut self.moments) {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            if g.dims() != var.dims() {
                bail!(
                    "adamw: gradient of {name} has shape {:?}, the variable {:?}",
                    g.dims(),
                    var.dims()
                );
            }
            match mom {
                Moments::Host(m, v) if fused_ok(g) => {
                    let g = g.contiguous()?;
                    let op = FusedStep {
                        hp,
                        m: RefCell::new(m),
                        v: RefCell::new(v),
                    };
                    var.as_tensor().inplace_op2(&g, &op)?;
                }
                Moments::Host(..) => bail!("adamw: gradient of {name} is not a CPU f32 tensor"),
                Moments::Device(m, v) => {
                    let g = g.affine(grad_scale, 0.0)?;
                    *m = ((&*m * c.beta1)? + (&g * (1.0 - c.beta1))?)?;
                    *v = ((&*v * c.beta2)? + (g.sqr()? * (1.0 - c.beta2))?)?;
                    let denom = (v.sqrt()?.affine(f64::from(hp.inv_sqrt_bc2), 0.0)? + c.eps)?;
                    let update = (m.affine(c.lr / bc1, 0.0)? / denom)?;
                    let p = var.as_tensor().affine(1.0 - c.lr * c.weight_decay, 0.0)?;
                    var.set(&(p - update)?)?;
                }
            }
        }
        Ok(())
    }

    /// The moments as tensors named `m.<var>` and `v.<var>` (on the variables' device).
    /// Save them with the weights and [`AdamW::steps`] to resume training.
    pub fn state(&self) -> Result<Vec<(String, Tensor)>> {
        let mut out = Vec::with_capacity(2 * self.vars.len());
        for ((name, var), mom) in self.vars.iter().zip(&self.moments) {
            let (m, v) = match mom {
                Moments::Host(m, v) => (
                    Tensor::from_slice(m, var.shape(), var.device())?,
                    Tensor::from_slice(v, var.shape(), var.device())?,
                ),
                Moments::Device(m, v) => (m.clone(), v.clone()),
            };
            out.push((alloc::format!("m.{name}"), m));
            out.push((alloc::format!("v.{name}"), v));
        }
        Ok(out)
    }

    /// Restores moments saved by [`AdamW::state`] and the step counter. Every variable's
    /// `m.<name>` and `v.<name>` must be present with the variable's shape; extra entries
    /// are ignored.
    pub fn load_state(&mut self, state: &[(String, Tensor)], steps: u64) -> Result<()> {
        let find = |key: &str, var: &Var| -> Result<Tensor> {
            let Some((_, t)) = state.iter().find(|(k, _)| k == key) else {
                bail!("adamw state: missing {key}");
            };
            if t.dims() != var.dims() {
                bail!(
                    "adamw state: {key} has shape {:?}, the variable {:?}",
                    t.dims(),
                    var.dims()
                );
            }
            t.to_device(var.device())?.to_dtype(var.dtype())
        };
        let mut loaded = Vec::with_capacity(self.vars.len());
        for (name, var) in &self.vars {
            let m = find(&alloc::format!("m.{name}"), var)?;
            let v = find(&alloc::format!("v.{name}"), var)?;
            loaded.push(if fused_ok(var) {
                Moments::Host(m.flatten_all()?.to_vec1()?, v.flatten_all()?.to_vec1()?)
            } else {
                Moments::Device(m, v)
            });
        }
        self.moments = loaded;
        self.t = steps;
        Ok(())
    }
}

#[derive(Clone, Copy, Debug)]
struct StepParams {
    scale: f32,
    beta1: f32,
    beta2: f32,
    step_size: f32,
    inv_sqrt_bc2: f32,
    eps: f32,
    decay: f32,
}

impl StepParams {
    fn apply(&self, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
        let (b1, b2) = (self.beta1, self.beta2);
        for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
            let g = g * self.scale;
            *m = b1 * *m + (1.0 - b1) * g;
            *v = b2 * *v + (1.0 - b2) * g * g;
            let denom = v.sqrt() * self.inv_sqrt_bc2 + self.eps;
            *p = *p * self.decay - self.step_size * *m / denom;
        }
    }
}

/// The in-place AdamW update of one CPU f32 variable; the moments are borrowed from the
/// optimiser for the duration of the call.
struct FusedStep<'a> {
    hp: StepParams,
    m: RefCell<&'a mut Vec<f32>>,
    v: RefCell<&'a mut Vec<f32>>,
}

/// Elements per rayon task of the fused update.
const STEP_CHUNK: usize = 1 << 15;

impl InplaceOp2 for FusedStep<'_> {
    fn name(&self) -> &'static str {
        "docir-adamw"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<()> {
        let (CpuStorage::F32(p), CpuStorage::F32(g)) = (s1, s2) else {
            bail!("adamw: parameter and gradient must be f32");
        };
        let (Some((p0, p1)), Some((g0, g1))) = (l1.contiguous_offsets(), l2.contiguous_offsets())
        else {
            bail!("adamw: parameter and gradient must be contiguous");
        };
        let (p, g) = (&mut p[p0..p1], &g[g0..g1]);
        let mut m_guard = self.m.borrow_mut();
        let mut v_guard = self.v.borrow_mut();
        let (m, v): (&mut [f32], &mut [f32]) = (&mut m_guard[..], &mut v_guard[..]);
        if g.len() != p.len() || m.len() != p.len() || v.len() != p.len() {
            bail!("adamw: parameter, gradient and moments differ in length");
        }
        let hp = self.hp;
        if p.len() <= STEP_CHUNK {
            hp.apply(p, g, m, v);
        } else {
            p.par_chunks_mut(STEP_CHUNK)
                .zip(g.par_chunks(STEP_CHUNK))
                .zip(m.par_chunks_mut(STEP_CHUNK))
                .zip(v.par_chunks_mut(STEP_CHUNK))
                .for_each(|(((p, g), m), v)| hp.apply(p, g, m, v));
        }
        Ok(())
    }
}

/// The global L2 norm of the gradients of `vars` (those that have one), as
/// `torch.nn.utils.clip_grad_norm_` computes it. CPU f32 gradients are read in place.
pub fn grad_norm(grads: &GradStore, vars: &[(String, Var)]) -> Result<f64> {
    let mut total = 0f64;
    for (_, var) in vars {
        let Some(g) = grads.get(var.as_tensor()) else {
            continue;
        };
        if fused_ok(g) && g.is_contiguous() {
            let (s, l) = g.storage_and_layout();
            if let (Storage::Cpu(CpuStorage::F32(d)), Some((a, b))) = (&*s, l.contiguous_offsets())
            {
                // Chunk sums in parallel, added in chunk order: rayon's own `sum` reduces in
                // a tree that depends on the thread count.
                let parts: Vec<f64> = d[a..b]
                    .par_chunks(STEP_CHUNK)
                    .map(|c| c.iter().map(|&x| f64::from(x) * f64::from(x)).sum::<f64>())
                    .collect();
                total += parts.iter().sum::<f64>();
                continue;
            }
        }
        total += g
            .to_dtype(DType::F64)?
            .sqr()?
            .sum_all()?
            .to_scalar::<f64>()?;
    }
    Ok(total.sqrt())
}

/// The factor `clip_grad_norm_(max_norm)` multiplies gradients by: `max_norm / (norm + 1e-6)`
/// when `norm > max_norm`, else 1.
pub fn clip_scale(norm: f64, max_norm: f64) -> f64 {
    if norm > max_norm {
        max_norm / (norm + 1e-6)
    } else {
        1.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// Reference Adam step written with plain f64 arithmetic.
    fn reference(p: &mut [f64], g: &[f64], m: &mut [f64], v: &mut [f64], t: i32, c: &AdamWConfig) {
        for i in 0..p.len() {
            m[i] = c.beta1 * m[i] + (1.0 - c.beta1) * g[i];
            v[i] = c.beta2 * v[i] + (1.0 - c.beta2) * g[i] * g[i];
            let mh = m[i] / (1.0 - c.beta1.powi(t));
            let vh = v[i] / (1.0 - c.beta2.powi(t));
            p[i] = p[i] * (1.0 - c.lr * c.weight_decay) - c.lr * mh / (vh.sqrt() + c.eps);
        }
    }

    fn run(dev_fused: bool, n: usize, steps: usize) -> (Vec<f32>, Vec<f64>) {
        let cfg = AdamWConfig {
            lr: 0.05,
            weight_decay: 0.1,
            ..AdamWConfig::default()
        };
        let init: Vec<f32> = (0..n).map(|i| ((i * 37 % 11) as f32 - 5.0) / 3.0).collect();
        let dtype = if dev_fused { DType::F32 } else { DType::F64 };
        let w = Var::from_tensor(
            &Tensor::from_vec(init.clone(), n, &Device::Cpu)
                .unwrap()
                .to_dtype(dtype)
                .unwrap(),
        )
        .unwrap();
        let target = Tensor::from_vec(
            (0..n).map(|i| (i % 7) as f32).collect::<Vec<_>>(),
            n,
            &Device::Cpu,
        )
        .unwrap()
        .to_dtype(dtype)
        .unwrap();
        let mut opt = AdamW::new(vec![("w".into(), w.clone())], cfg).unwrap();
        let mut p: Vec<f64> = init.iter().map(|&x| f64::from(x)).collect();
        let (mut m, mut v) = (vec![0.0; n], vec![0.0; n]);
        for t in 1..=steps {
            let loss = (w.as_tensor() - &target)
                .unwrap()
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap();
            let grads = loss.backward().unwrap();
            let norm = grad_norm(&grads, opt.vars()).unwrap();
            let g: Vec<f64> = p
                .iter()
                .enumerate()
                .map(|(i, x)| 2.0 * (x - (i % 7) as f64))
                .collect();
            let want = g.iter().map(|x| x * x).sum::<f64>().sqrt();
            assert!(
                (norm - want).abs() < 1e-3 * want.max(1.0),
                "norm {norm} vs {want}"
            );
            let s = clip_scale(norm, 1.0);
            opt.step(&grads, s).unwrap();
            let gs: Vec<f64> = g.iter().map(|x| x * s).collect();
            reference(&mut p, &gs, &mut m, &mut v, t as i32, &cfg);
        }
        let got = w
            .as_tensor()
            .to_dtype(DType::F32)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        (got, p)
    }

    #[test]
    fn fused_and_tensor_paths_match_plain_adamw() {
        // 70_000 elements take the parallel path of the fused update.
        for (fused, n) in [(true, 5), (true, 70_000), (false, 5)] {
            let (got, want) = run(fused, n, 4);
            for (i, (a, b)) in got.iter().zip(&want).enumerate() {
                assert!(
                    (f64::from(*a) - b).abs() < 1e-4,
                    "fused {fused} n {n} [{i}]: {a} vs {b}"
                );
            }
        }
    }

    #[test]
    fn state_round_trips_and_mismatches_are_named() {
        let w = Var::from_vec(vec![1.0f32, 2.0, 3.0], 3, &Device::Cpu).unwrap();
        let mut opt = AdamW::new(vec![("w".into(), w.clone())], AdamWConfig::default()).unwrap();
        let grads = w
            .as_tensor()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        opt.step(&grads, 1.0).unwrap();
        let state = opt.state().unwrap();
        let mut other = AdamW::new(vec![("w".into(), w.clone())], AdamWConfig::default()).unwrap();
        other.load_state(&state, opt.steps()).unwrap();
        assert_eq!(other.steps(), 1);
        assert_eq!(
            other.state().unwrap()[1].1.to_vec1::<f32>().unwrap(),
            state[1].1.to_vec1::<f32>().unwrap()
        );
        let err = other.load_state(&state[..1], 1).unwrap_err().to_string();
        assert!(err.contains("v.w"), "{err}");
        let bad = vec![
            (
                "m.w".to_string(),
                Tensor::zeros(2, DType::F32, &Device::Cpu).unwrap(),
            ),
            (
                "v.w".to_string(),
                Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap(),
            ),
        ];
        let err = other.load_state(&bad, 1).unwrap_err().to_string();
        assert!(err.contains("m.w") && err.contains("[2]"), "{err}");
    }

    #[test]
    fn clip_scale_is_torch_like() {
        assert_eq!(clip_scale(0.3, 0.5), 1.0);
        assert!((clip_scale(2.0, 0.5) - 0.5 / (2.0 + 1e-6)).abs() < 1e-12);
    }
}
