//! Fast CPU 2-D convolution for candle, with bias and ReLU fused.
//!
//! Stock candle 0.11 computes the input gradient of `conv2d` with a direct transposed
//! convolution loop (no gemm) and computes it even when the input is the image. This module
//! implements the convolution as a candle [`CustomOp3`] (input, weight, bias) whose forward,
//! weight/bias gradient and input gradient all go through im2col + `gemm`, processed in small
//! batches of images so the column buffer stays in cache, spread over the rayon pool.
//! The input gradient is skipped when [`ConvSpec::input_grad`] is false or the input does not
//! depend on a variable (an image).
//!
//! On other devices, or for dtypes other than f32, [`conv2d`] falls back to candle's own
//! `conv2d` + broadcast add + ReLU, so the same model runs on CUDA.
//!
//! The encoders use the faster [`direct`] kernel (no im2col, channels-last activations) on
//! CPU; this im2col + gemm op serves other shapes (padding) and is the reference its tests
//! compare against.
// gemm's entry point is an `unsafe fn` on raw pointers: this module is the one place that calls
// it, with extents checked against the slices right before each call.
#![allow(unsafe_code)]

pub mod direct;

use candle_core::{
    bail, CpuStorage, CustomOp3, DType, Layout, Module, Result, Shape, Storage, Tensor,
};
use gemm::Parallelism;
use rayon::prelude::*;

/// How a [`conv2d`] call convolves: NCHW input, OIHW weight, square stride and zero padding.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvSpec {
    /// Stride in both directions (≥ 1).
    pub stride: usize,
    /// Zero padding on every side.
    pub padding: usize,
    /// Apply ReLU to the output (fused; its mask is taken from the output in the backward).
    pub relu: bool,
    /// Compute the gradient with respect to the input. Set false for the first layer: the
    /// image never needs a gradient. It is skipped anyway when the input tracks no variable.
    pub input_grad: bool,
}

impl ConvSpec {
    /// A convolution with the given stride, no padding, ReLU, and input gradient.
    pub fn new(stride: usize) -> Self {
        Self {
            stride,
            padding: 0,
            relu: true,
            input_grad: true,
        }
    }
}

/// Output spatial size of a convolution along one axis; `None` if the kernel does not fit.
pub fn out_size(input: usize, kernel: usize, stride: usize, padding: usize) -> Option<usize> {
    let padded = input + 2 * padding;
    if stride == 0 || kernel == 0 || padded < kernel {
        return None;
    }
    Some((padded - kernel) / stride + 1)
}

/// `relu?(conv2d(x, w) + b)` for `x` `[N, C, H, W]`, `w` `[O, C, KH, KW]`, `b` `[O]`.
///
/// Differentiable with respect to `x` (unless `spec.input_grad` is false), `w` and `b`.
/// Uses the im2col + gemm kernels on CPU f32, candle's stock ops elsewhere.
pub fn conv2d(x: &Tensor, w: &Tensor, b: Option<&Tensor>, spec: ConvSpec) -> Result<Tensor> {
    let (_, c, _, _) = x.dims4()?;
    let (o, wc, _, _) = w.dims4()?;
    if c != wc {
        bail!("conv2d: input has {c} channels but the weight expects {wc}");
    }
    if spec.stride == 0 {
        bail!("conv2d: stride must be at least 1");
    }
    if let Some(b) = b {
        if b.dims() != [o] {
            bail!("conv2d: bias shape {:?}, expected [{o}]", b.dims());
        }
    }
    let fast = x.device().is_cpu() && x.dtype() == DType::F32 && w.dtype() == DType::F32;
    if !fast {
        let mut y = x.conv2d(w, spec.padding, spec.stride, 1, 1)?;
        if let Some(b) = b {
            y = y.broadcast_add(&b.reshape((1, o, 1, 1))?)?;
        }
        return if spec.relu { y.relu() } else { Ok(y) };
    }
    let zeros;
    let b = match b {
        Some(b) => b.contiguous()?,
        None => {
            zeros = Tensor::zeros(o, DType::F32, x.device())?;
            zeros.clone()
        }
    };
    x.contiguous()?
        .apply_op3(&w.contiguous()?, &b, FusedConv2d { spec })
}

/// A convolution layer holding its weight and bias, running through [`conv2d`].
#[derive(Clone, Debug)]
pub struct Conv2d {
    /// `[O, C, KH, KW]`.
    pub weight: Tensor,
    /// `[O]`.
    pub bias: Option<Tensor>,
    /// Stride, padding, fused ReLU, input gradient.
    pub spec: ConvSpec,
}

impl Module for Conv2d {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        conv2d(xs, &self.weight, self.bias.as_ref(), self.spec)
    }
}

/// The fused convolution as a candle custom op over (input, weight, bias).
#[derive(Clone, Copy, Debug)]
struct FusedConv2d {
    spec: ConvSpec,
}

/// Sizes of one convolution problem.
#[derive(Clone, Copy, Debug)]
struct Geom {
    n: usize,
    c: usize,
    h: usize,
    w: usize,
    o: usize,
    kh: usize,
    kw: usize,
    stride: usize,
    pad: usize,
    oh: usize,
    ow: usize,
}

/// Target size (f32 elements) of one im2col buffer: small enough to stay in L2.
const COLS_TARGET: usize = 256 * 1024;

impl Geom {
    fn new(x: &[usize], w: &[usize], spec: ConvSpec) -> Result<Self> {
        let (&[n, c, h, wd], &[o, wc, kh, kw]) = (x, w) else {
            bail!("conv2d: expected 4-d input and weight, got {x:?} and {w:?}");
        };
        if c != wc {
            bail!("conv2d: input has {c} channels but the weight expects {wc}");
        }
        let (Some(oh), Some(ow)) = (
            out_size(h, kh, spec.stride, spec.padding),
            out_size(wd, kw, spec.stride, spec.padding),
        ) else {
            bail!(
                "conv2d: kernel {kh}x{kw} does not fit input {h}x{wd} (padding {})",
                spec.padding
            );
        };
        Ok(Self {
            n,
            c,
            h,
            w: wd,
            o,
            kh,
            kw,
            stride: spec.stride,
            pad: spec.padding,
            oh,
            ow,
        })
    }
    /// Length of one im2col row: C·KH·KW.
    fn k(&self) -> usize {
        self.c * self.kh * self.kw
    }
    /// Output positions per image.
    fn p(&self) -> usize {
        self.oh * self.ow
    }
    fn img(&self) -> usize {
        self.c * self.h * self.w
    }
    fn out_img(&self) -> usize {
        self.o * self.p()
    }
    /// Images per chunk.
    fn chunk(&self) -> usize {
        (COLS_TARGET / (self.p() * self.k()).max(1)).clamp(1, self.n.max(1))
    }
    fn n_chunks(&self) -> usize {
        self.n.div_ceil(self.chunk())
    }
    /// gemm parallelism inside a chunk: only when there are too few chunks to share out.
    fn inner_par(&self) -> Parallelism {
        let threads = rayon::current_num_threads();
        if threads > 1 && self.n_chunks() < 2 * threads {
            Parallelism::Rayon(threads)
        } else {
            Parallelism::None
        }
    }
}

/// Output columns `ox` whose whole window lies inside the image: `lo..hi`.
fn interior(g: &Geom) -> (usize, usize) {
    let (s, pad) = (g.stride, g.pad);
    // ox·s - pad ≥ 0 and ox·s - pad + kw ≤ w
    let lo = pad.div_ceil(s).min(g.ow);
    let hi = if g.w + pad >= g.kw {
        ((g.w + pad - g.kw) / s + 1).min(g.ow)
    } else {
        0
    };
    (lo, hi.max(lo))
}

/// Copies `nb` images into `cols`, laid out `[nb·P, K]`: one row per output position holding
/// its receptive field in (channel, ky, kx) order; out-of-image taps are zero.
fn im2col(g: &Geom, x: &[f32], nb: usize, cols: &mut [f32]) {
    let (k, p) = (g.k(), g.p());
    let (s, pad, kw) = (g.stride, g.pad, g.kw);
    let (lo, hi) = interior(g);
    for b in 0..nb {
        let xi = &x[b * g.img()..(b + 1) * g.img()];
        for oy in 0..g.oh {
            let r0 = b * p + oy * g.ow;
            let rows = &mut cols[r0 * k..(r0 + g.ow) * k];
            for c in 0..g.c {
                for ki in 0..g.kh {
                    let col = (c * g.kh + ki) * kw;
                    let iy = (oy * s + ki) as isize - pad as isize;
                    if iy < 0 || iy as usize >= g.h {
                        for row in rows.chunks_exact_mut(k) {
                            row[col..col + kw].fill(0.0);
                        }
                        continue;
                    }
                    let src = &xi[(c * g.h + iy as usize) * g.w..][..g.w];
                    for (ox, row) in rows.chunks_exact_mut(k).enumerate() {
                        let dst = &mut row[col..col + kw];
                        if ox >= lo && ox < hi {
                            copy_taps(dst, &src[ox * s - pad..ox * s - pad + kw]);
                        } else {
                            let ix0 = (ox * s) as isize - pad as isize;
                            for (j, d) in dst.iter_mut().enumerate() {
                                let ix = ix0 + j as isize;
                                *d = if ix >= 0 && (ix as usize) < g.w {
                                    src[ix as usize]
                                } else {
                                    0.0
                                };
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Adds the `[nb·P, K]` column gradient back onto the `nb` images of `dx` (the adjoint of
/// [`im2col`]).
fn col2im(g: &Geom, cols: &[f32], nb: usize, dx: &mut [f32]) {
    let (k, p) = (g.k(), g.p());
    let (s, pad, kw) = (g.stride, g.pad, g.kw);
    let (lo, hi) = interior(g);
    for b in 0..nb {
        let xi = &mut dx[b * g.img()..(b + 1) * g.img()];
        for oy in 0..g.oh {
            let r0 = b * p + oy * g.ow;
            let rows = &cols[r0 * k..(r0 + g.ow) * k];
            for c in 0..g.c {
                for ki in 0..g.kh {
                    let col = (c * g.kh + ki) * kw;
                    let iy = (oy * s + ki) as isize - pad as isize;
                    if iy < 0 || iy as usize >= g.h {
                        continue;
                    }
                    let dst = &mut xi[(c * g.h + iy as usize) * g.w..][..g.w];
                    for (ox, row) in rows.chunks_exact(k).enumerate() {
                        let src = &row[col..col + kw];
                        if ox >= lo && ox < hi {
                            add_taps(&mut dst[ox * s - pad..ox * s - pad + kw], src);
                        } else {
                            let ix0 = (ox * s) as isize - pad as isize;
                            for (j, v) in src.iter().enumerate() {
                                let ix = ix0 + j as isize;
                                if ix >= 0 && (ix as usize) < g.w {
                                    dst[ix as usize] += v;
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}

/// `dst += src` for short rows, unrolled for the kernel widths the encoders use.
#[inline(always)]
fn add_taps(dst: &mut [f32], src: &[f32]) {
    fn add<const N: usize>(dst: &mut [f32], src: &[f32]) {
        let (d, s) = (&mut dst[..N], &src[..N]);
        for i in 0..N {
            d[i] += s[i];
        }
    }
    match dst.len() {
        8 => add::<8>(dst, src),
        4 => add::<4>(dst, src),
        3 => add::<3>(dst, src),
        _ => {
            for (d, s) in dst.iter_mut().zip(src) {
                *d += s;
            }
        }
    }
}

/// Short fixed-length copies compile to a few vector moves instead of a `memcpy` call.
#[inline(always)]
fn copy_taps(dst: &mut [f32], src: &[f32]) {
    match dst.len() {
        8 => dst[..8].copy_from_slice(&src[..8]),
        4 => dst[..4].copy_from_slice(&src[..4]),
        3 => dst[..3].copy_from_slice(&src[..3]),
        _ => dst.copy_from_slice(src),
    }
}

/// Row-major matrix view handed to [`matmul`]: element (i, j) at `data[i·rs + j·cs]`.
#[derive(Clone, Copy)]
struct Mat<'a> {
    data: &'a [f32],
    rs: usize,
    cs: usize,
}

/// `dst[m×n] (+)= a[m×k] · b[k×n]` with `dst` row-major (row stride `n`).
#[allow(clippy::too_many_arguments)]
fn matmul(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    accumulate: bool,
    a: Mat<'_>,
    b: Mat<'_>,
    par: Parallelism,
) {
    let last = |rows: usize, cols: usize, mat: &Mat<'_>| {
        if rows == 0 || cols == 0 {
            0
        } else {
            (rows - 1) * mat.rs + (cols - 1) * mat.cs + 1
        }
    };
    assert!(dst.len() >= m * n, "matmul: destination too small");
    assert!(a.data.len() >= last(m, k, &a), "matmul: lhs too small");
    assert!(b.data.len() >= last(k, n, &b), "matmul: rhs too small");
    if m == 0 || n == 0 {
        return;
    }
    // SAFETY: the asserts above check that every element gemm reads or writes
    // (dst: i·n + j for i < m, j < n; a: i·rs + l·cs for i < m, l < k; b likewise) lies
    // inside its slice; `dst` is borrowed mutably, so it aliases neither operand.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            par,
        );
    }
}

/// Forward: `out[N, O, OH, OW] = act(W · im2col(x) + b)`.
fn forward(g: &Geom, x: &[f32], w: &[f32], bias: &[f32], relu: bool) -> Vec<f32> {
    let (k, p, o) = (g.k(), g.p(), g.o);
    let bsz = g.chunk();
    let par = g.inner_par();
    let mut out = vec![0f32; g.n * g.out_img()];
    if out.is_empty() {
        return out;
    }
    out.par_chunks_mut(bsz * g.out_img())
        .enumerate()
        .for_each(|(ci, out_chunk)| {
            with_scratch(bsz * p * k + o * bsz * p, |buf| {
                let (cols, y) = buf.split_at_mut(bsz * p * k);
                let nb = out_chunk.len() / g.out_img();
                let r = nb * p;
                let x_chunk = &x[ci * bsz * g.img()..(ci * bsz + nb) * g.img()];
                im2col(g, x_chunk, nb, cols);
                // y[O, r] = W[O, K] · cols[r, K]ᵀ
                matmul(
                    o,
                    r,
                    k,
                    y,
                    false,
                    Mat {
                        data: w,
                        rs: k,
                        cs: 1,
                    },
                    Mat {
                        data: cols,
                        rs: 1,
                        cs: k,
                    },
                    par,
                );
                for b in 0..nb {
                    for (co, &bv) in bias.iter().enumerate() {
                        let src = &y[co * r + b * p..][..p];
                        let dst = &mut out_chunk[(b * o + co) * p..][..p];
                        if relu {
                            for (d, s) in dst.iter_mut().zip(src) {
                                *d = (s + bv).max(0.0);
                            }
                        } else {
                            for (d, s) in dst.iter_mut().zip(src) {
                                *d = s + bv;
                            }
                        }
                    }
                }
            })
        });
    out
}

std::thread_local! {
    /// Per-thread im2col / gemm scratch, kept between calls so that no step pays for fresh
    /// zeroed pages.
    static SCRATCH: core::cell::RefCell<Vec<f32>> = const { core::cell::RefCell::new(Vec::new()) };
}

/// Runs `f` on this thread's scratch buffer of at least `len` elements (contents arbitrary).
fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    // Taken out while in use: a nested call (rayon work stealing inside gemm) gets its own.
    let mut buf = SCRATCH.with(|s| s.take());
    if buf.len() < len {
        buf.resize(len, 0.0);
    }
    let r = f(&mut buf[..len]);
    SCRATCH.with(|s| {
        if s.borrow().len() < buf.len() {
            s.replace(buf);
        }
    });
    r
}

/// Per-thread accumulators and scratch buffers of the backward pass.
struct BwdAcc {
    dw: Vec<f32>,
    db: Vec<f32>,
}

impl BwdAcc {
    fn new(g: &Geom) -> Self {
        Self {
            dw: vec![0f32; g.o * g.k()],
            db: vec![0f32; g.o],
        }
    }
    fn merge(mut self, other: Self) -> Self {
        for (a, b) in self.dw.iter_mut().zip(&other.dw) {
            *a += b;
        }
        for (a, b) in self.db.iter_mut().zip(&other.db) {
            *a += b;
        }
        self
    }
}

/// Inputs of the backward pass, all contiguous.
struct BwdArgs<'a> {
    g: Geom,
    x: &'a [f32],
    w: &'a [f32],
    /// The forward output, for the ReLU mask.
    res: Option<&'a [f32]>,
    grad: &'a [f32],
}

impl BwdArgs<'_> {
    /// One chunk of images: bias and weight gradients into `acc`, input gradient into `dx`.
    fn chunk(&self, ci: usize, dx: Option<&mut [f32]>, acc: &mut BwdAcc, par: Parallelism) {
        let g = &self.g;
        let (k, p, o) = (g.k(), g.p(), g.o);
        let bsz = g.chunk();
        let i0 = ci * bsz;
        let nb = bsz.min(g.n - i0);
        let cols_len = bsz * p * k;
        let dcols_len = if dx.is_some() { cols_len } else { 0 };
        with_scratch(cols_len + o * bsz * p + dcols_len, |buf| {
            let (cols, rest) = buf.split_at_mut(cols_len);
            let (gm, dcols) = rest.split_at_mut(o * bsz * p);
            self.chunk_in(ci, nb, dx, acc, par, [cols, gm, dcols]);
        });
    }

    /// [`BwdArgs::chunk`] with its scratch buffers: im2col, masked output gradient, and
    /// column gradient.
    fn chunk_in(
        &self,
        ci: usize,
        nb: usize,
        dx: Option<&mut [f32]>,
        acc: &mut BwdAcc,
        par: Parallelism,
        [cols, gm, dcols]: [&mut [f32]; 3],
    ) {
        let g = &self.g;
        let (k, p, o) = (g.k(), g.p(), g.o);
        let i0 = ci * g.chunk();
        let r = nb * p;
        // gm[O, r]: the output gradient (ReLU-masked) of this chunk, channel-major.
        for b in 0..nb {
            for co in 0..o {
                let off = ((i0 + b) * o + co) * p;
                let src = &self.grad[off..off + p];
                let dst = &mut gm[co * r + b * p..][..p];
                match self.res {
                    Some(res) => {
                        for ((d, s), y) in dst.iter_mut().zip(src).zip(&res[off..off + p]) {
                            *d = if *y > 0.0 { *s } else { 0.0 };
                        }
                    }
                    None => dst.copy_from_slice(src),
                }
            }
        }
        for co in 0..o {
            acc.db[co] += gm[co * r..(co + 1) * r].iter().sum::<f32>();
        }
        im2col(g, &self.x[i0 * g.img()..(i0 + nb) * g.img()], nb, cols);
        // dW[O, K] += gm[O, r] · cols[r, K]
        matmul(
            o,
            k,
            r,
            &mut acc.dw,
            true,
            Mat {
                data: &*gm,
                rs: r,
                cs: 1,
            },
            Mat {
                data: &*cols,
                rs: k,
                cs: 1,
            },
            par,
        );
        if let Some(dx) = dx {
            // dcols[r, K] = gm[O, r]ᵀ · W[O, K]
            matmul(
                r,
                k,
                o,
                dcols,
                false,
                Mat {
                    data: &*gm,
                    rs: 1,
                    cs: r,
                },
                Mat {
                    data: self.w,
                    rs: k,
                    cs: 1,
                },
                par,
            );
            col2im(g, &*dcols, nb, dx);
        }
    }

    /// Returns (dx if asked, dW, db).
    fn run(&self, input_grad: bool) -> (Option<Vec<f32>>, Vec<f32>, Vec<f32>) {
        let g = &self.g;
        let par = g.inner_par();
        let bsz = g.chunk();
        let zero = || BwdAcc::new(g);
        if g.n == 0 {
            let acc = zero();
            return (input_grad.then(Vec::new), acc.dw, acc.db);
        }
        // Each chunk's partial sums on their own, added in chunk order: a rayon fold/reduce
        // would add them in a tree that depends on the thread count and the scheduling.
        let ordered = |parts: Vec<BwdAcc>| parts.into_iter().reduce(BwdAcc::merge);
        if input_grad {
            let mut dx = vec![0f32; g.n * g.img()];
            let parts: Vec<BwdAcc> = dx
                .par_chunks_mut(bsz * g.img())
                .enumerate()
                .map(|(ci, dxc)| {
                    let mut acc = zero();
                    self.chunk(ci, Some(dxc), &mut acc, par);
                    acc
                })
                .collect();
            let acc = ordered(parts).unwrap_or_else(zero);
            (Some(dx), acc.dw, acc.db)
        } else {
            let parts: Vec<BwdAcc> = (0..g.n_chunks())
                .into_par_iter()
                .map(|ci| {
                    let mut acc = zero();
                    self.chunk(ci, None, &mut acc, par);
                    acc
                })
                .collect();
            let acc = ordered(parts).unwrap_or_else(zero);
            (None, acc.dw, acc.db)
        }
    }
}

/// The contiguous f32 data of a CPU storage.
fn cpu_f32<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        bail!("conv2d: {what} must be f32");
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => bail!("conv2d: {what} must be contiguous"),
    }
}

impl CustomOp3 for FusedConv2d {
    fn name(&self) -> &'static str {
        "docir-conv2d"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = Geom::new(l1.dims(), l2.dims(), self.spec)?;
        let x = cpu_f32(s1, l1, "input")?;
        let w = cpu_f32(s2, l2, "weight")?;
        let b = cpu_f32(s3, l3, "bias")?;
        if b.len() != g.o {
            bail!("conv2d: bias has {} elements, expected {}", b.len(), g.o);
        }
        let out = forward(&g, x, w, b, self.spec.relu);
        Ok((CpuStorage::F32(out), Shape::from((g.n, g.o, g.oh, g.ow))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = Geom::new(x.dims(), w.dims(), self.spec)?;
        let input_grad = self.spec.input_grad && x.track_op();
        let relu = self.spec.relu;
        let grads = with_bwd_slices(x, w, res, grad, |[x, w, res, grad]| {
            let args = BwdArgs {
                g,
                x,
                w,
                res: relu.then_some(res),
                grad,
            };
            Ok(args.run(input_grad))
        })?;
        grads_to_tensors(x, w, grads)
    }
}

/// Runs `f` on the contiguous f32 data of a backward's input, weight, forward output and
/// output gradient (all on the CPU).
fn with_bwd_slices<R>(
    x: &Tensor,
    w: &Tensor,
    res: &Tensor,
    grad: &Tensor,
    f: impl FnOnce([&[f32]; 4]) -> Result<R>,
) -> Result<R> {
    let grad = grad.contiguous()?;
    let (xs, xl) = x.storage_and_layout();
    let (ws, wl) = w.storage_and_layout();
    let (rs, rl) = res.storage_and_layout();
    let (gs, gl) = grad.storage_and_layout();
    let (Storage::Cpu(xs), Storage::Cpu(ws), Storage::Cpu(rs), Storage::Cpu(gs)) =
        (&*xs, &*ws, &*rs, &*gs)
    else {
        bail!("conv2d: backward of the CPU kernel got a non-CPU tensor");
    };
    f([
        cpu_f32(xs, xl, "input")?,
        cpu_f32(ws, wl, "weight")?,
        cpu_f32(rs, rl, "output")?,
        cpu_f32(gs, gl, "output gradient")?,
    ])
}

/// Tensors shaped like `x`, `w` and the bias from a backward's (dx, dW, db).
fn grads_to_tensors(
    x: &Tensor,
    w: &Tensor,
    (dx, dw, db): (Option<Vec<f32>>, Vec<f32>, Vec<f32>),
) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
    let dev = x.device();
    let n_bias = db.len();
    let dx = match dx {
        Some(dx) => Some(Tensor::from_vec(dx, x.shape(), dev)?),
        None => None,
    };
    Ok((
        dx,
        Some(Tensor::from_vec(dw, w.shape(), dev)?),
        Some(Tensor::from_vec(db, n_bias, dev)?),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use proptest::prelude::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn rand_tensor(shape: &[usize], rng: &mut ChaCha8Rng) -> Tensor {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    fn max_rel(a: &Tensor, b: &Tensor) -> f32 {
        let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(a.len(), b.len());
        let scale = b.iter().fold(1e-3f32, |m, v| m.max(v.abs()));
        a.iter()
            .zip(&b)
            .fold(0.0f32, |m, (x, y)| m.max((x - y).abs() / scale))
    }

    /// The stock-candle reference of [`conv2d`].
    fn reference(x: &Tensor, w: &Tensor, b: &Tensor, spec: ConvSpec) -> Tensor {
        let o = w.dims()[0];
        let y = x
            .conv2d(w, spec.padding, spec.stride, 1, 1)
            .unwrap()
            .broadcast_add(&b.reshape((1, o, 1, 1)).unwrap())
            .unwrap();
        if spec.relu {
            y.relu().unwrap()
        } else {
            y
        }
    }

    /// Stock candle's output and (dx, dw, db). Its conv2d backward fails when the stride
    /// does not divide the input evenly (and it always computes dx), so it runs on the input
    /// cropped to the rows and columns the windows touch; the rest get zero input gradient.
    /// `None` if that crop is empty.
    fn stock(
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        probe: &Tensor,
        spec: ConvSpec,
    ) -> Option<(Tensor, [Tensor; 3])> {
        let (_, _, h, wd) = x.dims4().unwrap();
        let (_, _, oh, ow) = probe.dims4().unwrap();
        let k = w.dims()[2];
        let used = |o: usize, full: usize| {
            let u = (o - 1) * spec.stride + k;
            u.checked_sub(2 * spec.padding)
                .filter(|&u| u >= 1)
                .map(|u| u.min(full))
        };
        let (hu, wu) = (used(oh, h)?, used(ow, wd)?);
        // With padding a crop moves the far border: only exact fits can be compared.
        if spec.padding > 0 && (hu, wu) != (h, wd) {
            return None;
        }
        let xc = Var::from_tensor(&x.narrow(2, 0, hu).unwrap().narrow(3, 0, wu).unwrap()).unwrap();
        let (w, b) = (Var::from_tensor(w).unwrap(), Var::from_tensor(b).unwrap());
        let y = reference(&xc, &w, &b, spec);
        if y.dims() != probe.dims() {
            return None;
        }
        let g = (&y * probe).unwrap().sum_all().unwrap().backward().unwrap();
        let dx = g.get(&xc).unwrap();
        let dx = dx.pad_with_zeros(2, 0, h - hu).unwrap();
        let dx = dx.pad_with_zeros(3, 0, wd - wu).unwrap();
        Some((
            y,
            [dx, g.get(&w).unwrap().clone(), g.get(&b).unwrap().clone()],
        ))
    }

    /// Compares forward and all three gradients of the fast op with stock candle.
    #[allow(clippy::too_many_arguments)]
    fn check(
        n: usize,
        c: usize,
        h: usize,
        wd: usize,
        o: usize,
        k: usize,
        spec: ConvSpec,
        seed: u64,
    ) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let x = Var::from_tensor(&rand_tensor(&[n, c, h, wd], &mut rng)).unwrap();
        let w = Var::from_tensor(&rand_tensor(&[o, c, k, k], &mut rng)).unwrap();
        let b = Var::from_tensor(&rand_tensor(&[o], &mut rng)).unwrap();
        let probe = rand_tensor(
            &[
                n,
                o,
                out_size(h, k, spec.stride, spec.padding).unwrap(),
                out_size(wd, k, spec.stride, spec.padding).unwrap(),
            ],
            &mut rng,
        );
        let fast = conv2d(&x, &w, Some(&b), spec).unwrap();
        let gf = (&fast * &probe)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let slow = reference(x.as_tensor(), &w, &b, spec);
        assert!(max_rel(&fast, &slow) < 1e-4, "forward differs");
        let Some((_, [dx, dw, db])) = stock(&x, &w, &b, &probe, spec) else {
            return;
        };
        for (name, v, want) in [("weight", &w, &dw), ("bias", &b, &db)] {
            let e = max_rel(gf.get(v).unwrap(), want);
            assert!(e < 1e-4, "{name} gradient differs: {e}");
        }
        match (spec.input_grad, gf.get(&x)) {
            (true, Some(got)) => {
                let e = max_rel(got, &dx);
                assert!(e < 1e-4, "input gradient differs: {e}");
            }
            (false, None) => {}
            (want, got) => panic!("input gradient wanted {want}, present {}", got.is_some()),
        }
    }

    #[test]
    fn nature_cnn_shapes_match_stock_candle() {
        check(3, 4, 64, 64, 32, 8, ConvSpec::new(4), 1);
        check(2, 32, 15, 15, 64, 4, ConvSpec::new(2), 2);
        check(5, 64, 6, 6, 64, 3, ConvSpec::new(1), 3);
    }

    #[test]
    fn image_input_gets_no_gradient() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let x = rand_tensor(&[2, 3, 9, 9], &mut rng);
        let w = Var::from_tensor(&rand_tensor(&[4, 3, 3, 3], &mut rng)).unwrap();
        let y = conv2d(&x, &w, None, ConvSpec::new(2)).unwrap();
        let g = y.sum_all().unwrap().backward().unwrap();
        assert!(g.get(&x).is_none());
        assert!(g.get(&w).is_some());
    }

    #[test]
    fn gradients_match_finite_differences_with_padding() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let spec = ConvSpec {
            stride: 2,
            padding: 1,
            relu: false,
            input_grad: true,
        };
        let x = rand_tensor(&[2, 2, 7, 6], &mut rng);
        let wv: Vec<f32> = rand_tensor(&[54], &mut rng).to_vec1().unwrap();
        let probe = rand_tensor(&[2, 3, 4, 3], &mut rng);
        let loss = |wv: &[f32]| -> f64 {
            let w = Tensor::from_vec(wv.to_vec(), (3, 2, 3, 3), &Device::Cpu).unwrap();
            let y = conv2d(&x, &w, None, spec).unwrap();
            let l = (y * &probe).unwrap().sum_all().unwrap();
            f64::from(l.to_scalar::<f32>().unwrap())
        };
        let w =
            Var::from_tensor(&Tensor::from_vec(wv.clone(), (3, 2, 3, 3), &Device::Cpu).unwrap())
                .unwrap();
        let y = conv2d(&x, &w, None, spec).unwrap();
        let g = (y * &probe).unwrap().sum_all().unwrap().backward().unwrap();
        let gw = g
            .get(&w)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let eps = 1e-2f32;
        // The input gradient, by the same central differences on x.
        let xv: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
        let w_t = Tensor::from_vec(wv.clone(), (3, 2, 3, 3), &Device::Cpu).unwrap();
        let xvar = Var::from_tensor(&x).unwrap();
        let y = conv2d(&xvar, &w_t, None, spec).unwrap();
        let g = (y * &probe).unwrap().sum_all().unwrap().backward().unwrap();
        let gx = g
            .get(&xvar)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let loss_x = |xv: &[f32]| -> f64 {
            let xt = Tensor::from_vec(xv.to_vec(), (2, 2, 7, 6), &Device::Cpu).unwrap();
            let l = (conv2d(&xt, &w_t, None, spec).unwrap() * &probe)
                .unwrap()
                .sum_all()
                .unwrap();
            f64::from(l.to_scalar::<f32>().unwrap())
        };
        for i in (0..xv.len()).step_by(3) {
            let (mut up, mut dn) = (xv.clone(), xv.clone());
            up[i] += eps;
            dn[i] -= eps;
            let fd = (loss_x(&up) - loss_x(&dn)) / (2.0 * f64::from(eps));
            assert!(
                (fd - f64::from(gx[i])).abs() < 2e-3,
                "x[{i}]: fd {fd} vs {}",
                gx[i]
            );
        }
        for i in (0..wv.len()).step_by(5) {
            let (mut up, mut dn) = (wv.clone(), wv.clone());
            up[i] += eps;
            dn[i] -= eps;
            let fd = (loss(&up) - loss(&dn)) / (2.0 * f64::from(eps));
            // The loss is linear in w, so central differences are exact up to f32 rounding.
            assert!(
                (fd - f64::from(gw[i])).abs() < 2e-3,
                "w[{i}]: fd {fd} vs {}",
                gw[i]
            );
        }
    }

    #[test]
    fn falls_back_for_other_dtypes() {
        let x = Tensor::ones((1, 1, 4, 4), DType::F64, &Device::Cpu).unwrap();
        let w = Tensor::ones((1, 1, 2, 2), DType::F64, &Device::Cpu).unwrap();
        let y = conv2d(&x, &w, None, ConvSpec::new(2)).unwrap();
        assert_eq!(y.dims(), [1, 1, 2, 2]);
        assert_eq!(
            y.flatten_all().unwrap().to_vec1::<f64>().unwrap(),
            vec![4.0; 4]
        );
    }

    #[test]
    fn rejects_mismatched_channels_and_big_kernels() {
        let x = Tensor::zeros((1, 2, 4, 4), DType::F32, &Device::Cpu).unwrap();
        let w = Tensor::zeros((1, 3, 2, 2), DType::F32, &Device::Cpu).unwrap();
        assert!(conv2d(&x, &w, None, ConvSpec::new(1)).is_err());
        let w = Tensor::zeros((1, 2, 5, 5), DType::F32, &Device::Cpu).unwrap();
        assert!(conv2d(&x, &w, None, ConvSpec::new(1)).is_err());
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]
        #[test]
        fn random_shapes_match_stock_candle(
            n in 1usize..4, c in 1usize..5, extra in 0usize..8, o in 1usize..6,
            k in 1usize..5, stride in 1usize..4, padding in 0usize..2,
            relu: bool, input_grad: bool, seed: u64,
        ) {
            let h = k + extra;
            let wd = k + (extra * 3) % 7;
            check(n, c, h, wd, o, k, ConvSpec { stride, padding, relu, input_grad }, seed);
        }
    }
}
