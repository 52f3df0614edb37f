//! Observation shapes per method, network outputs, checkpoint round trip and mismatch
//! reports, on the toy reach env's observations (docir-sim's types).

use candle_core::{Device, Tensor};
use docir_policy::actor_critic::{ActorCritic, PolicyConfig};
use docir_policy::checkpoint::{self, load_policy, save_policy, MODEL_FILE};
use docir_policy::obs::{Method, ObsEncoder, ObsSpec};
use docir_policy::toy::{ReachConfig, ReachEnv};
use docir_policy::PolicyError;
use docir_sim::config::EnvConfig;
use docir_sim::env::Env;
use rand::SeedableRng;

const SIZE: usize = 32;

fn observations(n: usize) -> Vec<docir_sim::env::Observation> {
    (0..n)
        .map(|i| {
            let mut e = ReachEnv::new(ReachConfig {
                size: SIZE,
                objects: 3,
                ..ReachConfig::default()
            });
            e.reset(i as u64).unwrap()
        })
        .collect()
}

fn spec(method: Method) -> ObsSpec {
    let mut s = ObsSpec::new(method, SIZE, SIZE, 3);
    s.state_dim = ReachEnv::STATE_DIM;
    s
}

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("docir-policy-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn image_shapes_per_method() {
    let obs = observations(4);
    for (method, groups, channels) in [
        (Method::Docir, 3, 4),
        (Method::Ocr, 4, 4),
        (Method::Flat, 1, 3),
        (Method::AblationA, 2, 4),
        (Method::AblationB, 2, 4),
        (Method::AblationC, 2, 4),
        (Method::State, 0, 0),
    ] {
        let spec = spec(method);
        let mut enc = ObsEncoder::new(spec.clone()).unwrap();
        let batch = enc.encode(&obs).unwrap();
        let x = batch.to_tensors(&spec, &Device::Cpu).unwrap();
        match &x.images {
            Some(t) => assert_eq!(t.dims(), [4, 2, groups, channels, SIZE, SIZE], "{method}"),
            None => assert_eq!(method, Method::State),
        }
        assert_eq!(x.proprio.dims(), [4, 26]);
        assert_eq!(
            x.target.is_some(),
            matches!(method, Method::Ocr | Method::Flat)
        );
        assert_eq!(
            x.state.as_ref().map(|s| s.dims().to_vec()),
            (method == Method::State).then(|| vec![4, 6])
        );
        // The network accepts it and gives one value per sample.
        let net = ActorCritic::new(PolicyConfig::new(spec.clone()), &Device::Cpu, 1).unwrap();
        let v = net.value(&x).unwrap();
        assert_eq!(v.dims(), [4]);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let out = net.action_and_value(&x, None, Some(&mut rng)).unwrap();
        assert_eq!(out.action.dims(), [4, 4]);
        // Re-scoring the sampled actions gives the same log-probabilities.
        let again = net.action_and_value(&x, Some(&out.action), None).unwrap();
        let d = (out.logprob - again.logprob)
            .unwrap()
            .abs()
            .unwrap()
            .max(0)
            .unwrap();
        assert!(d.to_scalar::<f32>().unwrap() < 1e-5);
    }
}

#[test]
fn docir_interest_group_holds_only_the_target() {
    let obs = observations(1);
    let spec = spec(Method::Docir);
    let mut enc = ObsEncoder::new(spec.clone()).unwrap();
    let b = enc.encode(&obs).unwrap();
    let hw = SIZE * SIZE;
    // Group 1 (objects of interest), mask channel 3 of the base view: the target's 3x3 square.
    let mask = &b.images[(4 + 3) * hw..(4 + 4) * hw];
    assert_eq!(mask.iter().filter(|&&m| m == 255).count(), 9);
    let target_id = obs[0].id_map.objects()[obs[0].target];
    for (m, s) in mask.iter().zip(&obs[0].base.seg) {
        assert_eq!(*m == 255, *s == target_id);
    }
}

#[test]
fn a_measured_observation_encodes_as_the_simulated_one_without_privileged_state() {
    // What a robot measures (frames, ids, proprioception, the named target) is all an image
    // policy reads; a state policy needs what nothing measured and says so.
    let sim = observations(2);
    let measured: Vec<_> = sim
        .iter()
        .map(|o| {
            docir_sim::env::Observation::measured(
                o.base.clone(),
                o.wrist.clone(),
                o.proprio,
                o.target,
                o.id_map.clone(),
            )
        })
        .collect();
    assert!(measured.iter().all(|o| o.state.is_none()));
    for method in [Method::Docir, Method::Flat, Method::AblationA] {
        let from_sim = ObsEncoder::new(spec(method)).unwrap().encode(&sim).unwrap();
        let from_robot = ObsEncoder::new(spec(method))
            .unwrap()
            .encode(&measured)
            .unwrap();
        assert_eq!(from_sim.images, from_robot.images, "{method:?}");
        assert_eq!(from_sim.proprio, from_robot.proprio, "{method:?}");
        assert_eq!(from_sim.target, from_robot.target, "{method:?}");
    }
    let err = ObsEncoder::new(spec(Method::State))
        .unwrap()
        .encode(&measured)
        .unwrap_err();
    assert!(
        matches!(&err, PolicyError::ObsMismatch { what, .. } if what.contains("privileged")),
        "{err}"
    );
}

#[test]
fn wrong_image_size_is_reported() {
    let obs = observations(1);
    let mut spec = spec(Method::Docir);
    spec.width = 16;
    spec.height = 16;
    let mut enc = ObsEncoder::new(spec).unwrap();
    let err = enc.encode(&obs).unwrap_err();
    assert!(matches!(err, PolicyError::ObsMismatch { .. }), "{err}");
    assert!(err.to_string().contains("32x32"), "{err}");
}

#[test]
fn same_seed_same_network() {
    let cfg = PolicyConfig::new(spec(Method::Ocr));
    let a = ActorCritic::new(cfg.clone(), &Device::Cpu, 5).unwrap();
    let b = ActorCritic::new(cfg.clone(), &Device::Cpu, 5).unwrap();
    let c = ActorCritic::new(cfg, &Device::Cpu, 6).unwrap();
    let sum = |n: &ActorCritic| -> Vec<f32> {
        n.named_vars()
            .iter()
            .map(|(_, v)| {
                v.as_tensor()
                    .abs()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
            })
            .collect()
    };
    assert_eq!(sum(&a), sum(&b));
    assert_ne!(sum(&a), sum(&c));
}

#[test]
fn checkpoint_round_trip_and_mismatch_report() {
    let dir = tmp("ckpt");
    let obs = observations(3);
    let spec = spec(Method::Docir);
    let net = ActorCritic::new(PolicyConfig::new(spec.clone()), &Device::Cpu, 3).unwrap();
    save_policy(&dir, &net, &EnvConfig::default()).unwrap();
    let (back, cfg) = load_policy(&dir, &Device::Cpu).unwrap();
    assert_eq!(&cfg.policy, net.config());
    let x = ObsEncoder::new(spec.clone())
        .unwrap()
        .encode(&obs)
        .unwrap()
        .to_tensors(&spec, &Device::Cpu)
        .unwrap();
    let (v1, v2) = (net.value(&x).unwrap(), back.value(&x).unwrap());
    assert_eq!(v1.to_vec1::<f32>().unwrap(), v2.to_vec1::<f32>().unwrap());

    // A network with another trunk width: every difference is named.
    let mut other_cfg = PolicyConfig::new(spec);
    other_cfg.hidden = vec![512, 256];
    let other = ActorCritic::new(other_cfg, &Device::Cpu, 3).unwrap();
    let err = checkpoint::load_weights(&other, &dir.join(MODEL_FILE)).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, PolicyError::CheckpointMismatch { .. }));
    assert!(
        msg.contains("trunk.1.weight: expected shape [256, 512], found [512, 512]"),
        "{msg}"
    );
    assert!(msg.contains("critic.weight"), "{msg}");

    // Missing and unexpected tensors.
    let mut tensors = candle_core::safetensors::load(dir.join(MODEL_FILE), &Device::Cpu).unwrap();
    tensors.remove("critic.bias");
    tensors.insert(
        "extra.weight".into(),
        Tensor::zeros(3, candle_core::DType::F32, &Device::Cpu).unwrap(),
    );
    let report = checkpoint::mismatch_report(&back, &tensors);
    assert!(report.contains("missing tensor critic.bias"), "{report}");
    assert!(
        report.contains("unexpected tensor extra.weight"),
        "{report}"
    );

    // A missing file is an I/O error naming it.
    let err = load_policy(&dir.join("nope"), &Device::Cpu).unwrap_err();
    assert!(err.to_string().contains("nope"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}
