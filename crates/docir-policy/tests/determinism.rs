//! Determinism that is tested, not claimed: PPO on the pixel reach task (DOCIR images, so
//! the convolutions' forward and backward, the MLP, the gradient norm and the optimiser all
//! run) gives the same weights, bit for bit, on one thread and on two, and twice on one.

use candle_core::Device;
use docir_policy::actor_critic::{ActorCritic, PolicyConfig};
use docir_policy::obs::{Method, ObsSpec};
use docir_policy::ppo::{Ppo, PpoConfig};
use docir_policy::toy::{ReachConfig, ReachEnv};
use docir_policy::venv::EnvPool;

/// The weights (name, f32 bits) after `iters` PPO iterations, and every iteration's losses.
fn train(iters: u64, minibatches: usize) -> (Vec<(String, Vec<u32>)>, Vec<String>) {
    let env = ReachConfig {
        size: 32,
        ..ReachConfig::default()
    };
    let mut spec = ObsSpec::new(Method::Docir, env.size, env.size, env.objects);
    spec.state_dim = ReachEnv::STATE_DIM;
    spec.cameras = vec![docir_policy::obs::CameraView::Base];
    let mut policy = PolicyConfig::new(spec);
    policy.hidden = vec![64, 64];
    policy.proprio_hidden = 32;
    policy.encoder.out_dim = 32;
    let cfg = PpoConfig {
        seed: 3,
        total_timesteps: iters * 8 * 16,
        num_envs: 8,
        num_steps: 16,
        num_minibatches: minibatches,
        update_epochs: 2,
        ..PpoConfig::default()
    };
    let agent = ActorCritic::new(policy, &Device::Cpu, 3).unwrap();
    let mut ppo = Ppo::new(cfg.clone(), agent).unwrap();
    let mut pool = EnvPool::from_envs(
        (0..cfg.num_envs).map(|_| ReachEnv::new(env)).collect(),
        3 << 32,
    );
    ppo.start(&mut pool).unwrap();
    let mut losses = Vec::new();
    while !ppo.done() {
        let m = ppo.iterate(&mut pool).unwrap();
        let mut keys: Vec<&String> = m.keys().filter(|k| k.starts_with("losses/")).collect();
        keys.sort();
        losses.push(
            keys.iter()
                .map(|k| format!("{k}={:x}", m[*k].to_bits()))
                .collect::<Vec<_>>()
                .join(" "),
        );
    }
    let weights = ppo
        .agent
        .named_vars()
        .into_iter()
        .map(|(name, v)| {
            let bits = v
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
                .iter()
                .map(|x| x.to_bits())
                .collect();
            (name, bits)
        })
        .collect();
    (weights, losses)
}

fn on_threads<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> T {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(f)
}

#[test]
fn training_gives_the_same_weights_on_one_thread_and_two() {
    // Minibatches of 64 samples (small convolution batches) and of 16.
    for minibatches in [2, 8] {
        let one = on_threads(1, || train(3, minibatches));
        let again = on_threads(1, || train(3, minibatches));
        assert!(one == again, "two runs on one thread differ");
        let two = on_threads(2, || train(3, minibatches));
        assert_eq!(one.1, two.1, "losses differ between 1 and 2 threads");
        for ((name, a), (_, b)) in one.0.iter().zip(&two.0) {
            assert!(a == b, "{name} differs between 1 and 2 threads");
        }
        // The weights moved (else the comparison proves little).
        let fresh = on_threads(1, || train(0, minibatches));
        assert!(one.0 != fresh.0);
    }
}
