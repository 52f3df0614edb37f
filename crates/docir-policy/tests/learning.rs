//! CI-sized learning test: PPO on the pixel reach task (`docir_policy::toy`, 32² DOCIR
//! images, a varying target among two squares) must beat the untrained policy by a wide
//! margin within a minute. The target is visible only in the images, so this fails if the
//! advantages, the gradient, the observation pipeline or the optimiser are broken.

use candle_core::Device;
use docir_policy::actor_critic::{ActorCritic, PolicyConfig};
use docir_policy::eval::evaluate;
use docir_policy::obs::{Method, ObsSpec};
use docir_policy::ppo::{Ppo, PpoConfig};
use docir_policy::toy::{ReachConfig, ReachEnv};
use docir_policy::venv::EnvPool;

fn setup(seed: u64, total: u64) -> (Ppo, EnvPool<ReachEnv>) {
    let env = ReachConfig {
        size: 32,
        ..ReachConfig::default()
    };
    let method: Method = std::env::var("TOY_METHOD")
        .unwrap_or("docir".into())
        .parse()
        .unwrap();
    let mut spec = ObsSpec::new(method, env.size, env.size, env.objects);
    spec.state_dim = ReachEnv::STATE_DIM;
    // Both toy cameras see the same picture: one is enough.
    spec.cameras = vec![docir_policy::obs::CameraView::Base];
    let mut policy = PolicyConfig::new(spec);
    policy.hidden = vec![128, 128];
    policy.proprio_hidden = 64;
    policy.encoder.out_dim = 64;
    let ppo_cfg = PpoConfig {
        seed,
        total_timesteps: total,
        num_envs: 16,
        num_steps: 32,
        num_minibatches: 4,
        update_epochs: 4,
        learning_rate: 1e-3,
        gamma: 0.8,
        gae_lambda: 0.9,
        ..PpoConfig::default()
    };
    let agent = ActorCritic::new(policy, &Device::Cpu, seed).unwrap();
    let ppo = Ppo::new(ppo_cfg.clone(), agent).unwrap();
    let pool = EnvPool::from_envs(
        (0..ppo_cfg.num_envs).map(|_| ReachEnv::new(env)).collect(),
        seed << 32,
    );
    (ppo, pool)
}

#[test]
fn ppo_learns_pixel_reach_within_a_minute() {
    let t0 = std::time::Instant::now();
    // 60 iterations (~13 s): at 40 this seed passed by 0.04 and a change of the rollout's
    // float rounding (its forwards on the packed weights) moved it to 0.39; at 60 it
    // reaches 0.77 from 0.08.
    let iters: u64 = std::env::var("TOY_ITERS")
        .map(|s| s.parse().unwrap())
        .unwrap_or(60);
    let (mut ppo, mut pool) = setup(7, iters * 512);
    let mut eval_envs: Vec<ReachEnv> = (0..16)
        .map(|_| {
            ReachEnv::new(ReachConfig {
                size: 32,
                ..ReachConfig::default()
            })
        })
        .collect();
    let before = evaluate(&ppo.agent, &mut eval_envs, 64, 0).unwrap();
    ppo.start(&mut pool).unwrap();
    while !ppo.done() {
        let m = ppo.iterate(&mut pool).unwrap();
        eprintln!(
            "it {} step {} return {:.2} success {:.2} kl {:.3} ev {:.2} sps {:.0} ({:.1}s)",
            m["iteration"],
            m["global_step"],
            m["charts/episodic_return"],
            m["charts/success_rate"],
            m["losses/approx_kl"],
            m["losses/explained_variance"],
            m["charts/SPS"],
            t0.elapsed().as_secs_f64()
        );
    }
    let after = evaluate(&ppo.agent, &mut eval_envs, 64, 0).unwrap();
    eprintln!("before {before:?}\nafter {after:?}");
    assert!(
        after.success_rate >= before.success_rate + 0.4,
        "success {:.2} -> {:.2}",
        before.success_rate,
        after.success_rate
    );
    assert!(after.mean_length < before.mean_length - 4.0);
}
