//! The convolution stack's shared fill (`conv::direct`: a label's windows computed once,
//! forward and backward) on the simulator's own observations, against every window
//! computed: the outputs bit for bit, every gradient to float rounding.

use candle_core::{Device, Tensor, Var};
use docir_policy::conv::direct::{conv_stack_images, set_share_windows};
use docir_policy::conv::ConvSpec;
use docir_policy::obs::{Method, ObsEncoder, ObsSpec};
use docir_sim::api::Action;
use docir_sim::config::{EnvConfig, TargetMode, TaskKind};
use docir_sim::env::{Env, SimEnv};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// `u8 [N, views, groups, C, H, W]` images of `steps` random-action steps in each of a few
/// episodes.
fn images(method: Method, cubes: usize, plates: usize) -> Tensor {
    let cfg = EnvConfig {
        task: TaskKind::Pick,
        target: TargetMode::Varying,
        cubes,
        plates,
        ..EnvConfig::default()
    };
    let (w, h) = (cfg.width, cfg.height);
    let mut env = SimEnv::new(cfg).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let mut obs = Vec::new();
    for episode in 0..4 {
        obs.push(env.reset(episode).unwrap());
        for _ in 0..5 {
            let a = Action {
                delta: core::array::from_fn(|_| rng.random_range(-1.0..1.0)),
                gripper: rng.random_range(-1.0..1.0),
            };
            obs.push(env.step(&a).unwrap().obs);
        }
    }
    let spec = ObsSpec::new(method, w, h, cubes + plates);
    let mut enc = ObsEncoder::new(spec.clone()).unwrap();
    let batch = enc.encode(&obs).unwrap();
    batch
        .to_tensors(&spec, &Device::Cpu)
        .unwrap()
        .images
        .unwrap()
}

fn flat(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

#[test]
fn sharing_the_fill_changes_the_gradients_by_rounding_only() {
    for (method, cubes, plates) in [(Method::Docir, 3, 2), (Method::Ocr, 4, 3)] {
        let images = images(method, cubes, plates);
        let c = images.dims()[3];
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let (mut ci, mut vars) = (c, Vec::new());
        for (o, k) in [(16, 4), (32, 3), (32, 3)] {
            let n = o * ci * k * k;
            // Kaiming-like scale, so the ReLUs keep some channels and zero others.
            let s = (2.0 / (ci * k * k) as f32).sqrt();
            let w: Vec<f32> = (0..n).map(|_| rng.random_range(-s..s)).collect();
            let b: Vec<f32> = (0..o).map(|_| rng.random_range(-0.1..0.1)).collect();
            vars.push((
                Var::from_tensor(&Tensor::from_vec(w, (o, ci, k, k), &Device::Cpu).unwrap())
                    .unwrap(),
                Var::from_tensor(&Tensor::from_vec(b, o, &Device::Cpu).unwrap()).unwrap(),
            ));
            ci = o;
        }
        let layers: Vec<(&Tensor, &Tensor, ConvSpec)> = vars
            .iter()
            .zip([4, 2, 1])
            .map(|((w, b), s)| (w.as_tensor(), b.as_tensor(), ConvSpec::new(s)))
            .collect();
        for view in 0..images.dims()[1] {
            let run = |share: bool| {
                set_share_windows(share);
                let y = conv_stack_images(&images, view, &layers).unwrap();
                // A loss whose gradient differs from row to row, as fc's does.
                let r: Vec<f32> = (0..y.elem_count())
                    .map(|i| ((i * 7919) % 101) as f32 / 101.0)
                    .collect();
                let r = Tensor::from_vec(r, y.shape(), &Device::Cpu).unwrap();
                let g = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
                set_share_windows(true);
                let mut out = vec![flat(&y)];
                for (w, b) in &vars {
                    out.push(flat(g.get(w).unwrap()));
                    out.push(flat(g.get(b).unwrap()));
                }
                out
            };
            let (shared, every) = (run(true), run(false));
            assert_eq!(
                shared[0], every[0],
                "{method:?}, view {view}: outputs differ"
            );
            for (i, (a, b)) in shared.iter().zip(&every).enumerate().skip(1) {
                let scale = b.iter().fold(0f32, |m, v| m.max(v.abs()));
                let err = a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs()));
                assert!(
                    err <= 1e-5 * scale,
                    "{method:?}, view {view}: gradient {i} off by {err} (largest {scale})"
                );
            }
        }
    }
}
