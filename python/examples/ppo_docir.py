"""PPO on DOCIR observations in one file, CleanRL style, on docir's Rust vector env.

The network and hyper-parameters are the Rust trainer's defaults (docir-policy `PpoConfig`,
`PolicyConfig`): per camera one compact CNN shared by its three groups (robot | objects of
interest | obstacles, masked RGB + mask), proprioception through a 256 layer, a 512-512 trunk,
a Gaussian arm head with a state-independent log-std (sample clipped into [-1, 1], log-prob
of the unclipped sample), a Bernoulli gripper and a value head; 32 envs x 64 steps, 8
minibatches, 2 epochs, gamma = lambda = 0.9, a successful termination bootstrapped as
absorbing (r / (1 - gamma)). Evaluation uses the Rust trainer's seed sets: selection episodes
during training, the test episodes for the best checkpoint at the end.

    .venv-torch/bin/python python/examples/ppo_docir.py --total-timesteps 200000 --out runs/ppo-py

writes `metrics.csv` (one row per rollout and per evaluation) and `best.pt` to `--out`, and
prints a JSON object as its last line.
"""

import argparse
import csv
import json
import os
import random
import time

import numpy as np
import torch
import torch.nn as nn
from gymnasium.vector import AutoresetMode

import docir

# docir-policy's eval.rs: selection and test episodes, disjoint from training's.
SELECTION_SEED_BASE = 1 << 60
TEST_SEED_BASE = SELECTION_SEED_BASE + (1 << 59)


def parse_args():
    p = argparse.ArgumentParser()
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--total-timesteps", type=int, default=200_000)
    p.add_argument("--task", default="pick")
    p.add_argument("--target", default="varying")
    p.add_argument("--cubes", type=int, default=2)
    p.add_argument("--plates", type=int, default=1)
    p.add_argument("--num-envs", type=int, default=32)
    p.add_argument("--num-steps", type=int, default=64)
    p.add_argument("--learning-rate", type=float, default=3e-4)
    p.add_argument("--gamma", type=float, default=0.9)
    p.add_argument("--gae-lambda", type=float, default=0.9)
    p.add_argument("--num-minibatches", type=int, default=8)
    p.add_argument("--update-epochs", type=int, default=2)
    p.add_argument("--clip-coef", type=float, default=0.2)
    p.add_argument("--vf-coef", type=float, default=0.5)
    p.add_argument("--max-grad-norm", type=float, default=0.5)
    p.add_argument("--target-kl", type=float, default=0.2)
    p.add_argument("--eval-every", type=int, default=25_000)
    p.add_argument("--eval-episodes", type=int, default=50)
    p.add_argument("--test-episodes", type=int, default=100)
    p.add_argument("--threads", type=int, default=1, help="torch and env threads")
    p.add_argument("--out", default="runs/ppo-py")
    return p.parse_args()


def layer_init(layer, std=np.sqrt(2), bias=0.0):
    nn.init.orthogonal_(layer.weight, std)
    nn.init.constant_(layer.bias, bias)
    return layer


class Encoder(nn.Module):
    """docir-policy's compact CNN: 4x4/4 -> 16, 3x3/2 -> 32, 3x3/1 -> 32, linear -> 128."""

    def __init__(self, size=64, channels=4, out_dim=128):
        super().__init__()
        self.net = nn.Sequential(
            layer_init(nn.Conv2d(channels, 16, 4, 4)), nn.ReLU(),
            layer_init(nn.Conv2d(16, 32, 3, 2)), nn.ReLU(),
            layer_init(nn.Conv2d(32, 32, 3, 1)), nn.ReLU(), nn.Flatten())
        with torch.no_grad():
            n = self.net(torch.zeros(1, channels, size, size)).shape[1]
        self.fc = nn.Sequential(layer_init(nn.Linear(n, out_dim)), nn.ReLU())

    def forward(self, x):
        return self.fc(self.net(x))


class Agent(nn.Module):
    def __init__(self, groups=3, size=64, proprio_dim=docir.PROPRIO_DIM):
        super().__init__()
        self.groups = groups
        self.encoders = nn.ModuleList([Encoder(size), Encoder(size)])  # base, wrist
        self.proprio = layer_init(nn.Linear(proprio_dim, 256))
        latent = 256 + 2 * groups * 128
        self.trunk = nn.Sequential(layer_init(nn.Linear(latent, 512)), nn.ReLU(),
                                   layer_init(nn.Linear(512, 512)), nn.ReLU())
        self.actor_mean = layer_init(nn.Linear(512, 3), std=0.01)
        self.gripper = layer_init(nn.Linear(512, 1), std=0.01)
        self.critic = layer_init(nn.Linear(512, 1), std=1.0)
        self.actor_logstd = nn.Parameter(torch.full((1, 3), -0.5))

    def latent(self, images, proprio):
        """images: uint8 [n, views, groups, 4, H, W]."""
        n = images.shape[0]
        x = images.float() / 255.0
        parts = [torch.relu(self.proprio(proprio))]
        for v, enc in enumerate(self.encoders):
            f = enc(x[:, v].reshape(n * self.groups, *x.shape[3:]))
            parts.append(f.reshape(n, -1))
        return self.trunk(torch.cat(parts, dim=1))

    def value(self, images, proprio):
        return self.critic(self.latent(images, proprio)).squeeze(-1)

    def act(self, images, proprio, action=None, deterministic=False):
        h = self.latent(images, proprio)
        mean, logit = self.actor_mean(h), self.gripper(h).squeeze(-1)
        arm = torch.distributions.Normal(mean, self.actor_logstd.expand_as(mean).exp())
        grip = torch.distributions.Bernoulli(logits=logit)
        if action is None:
            if deterministic:
                action = torch.cat([mean, (logit > 0).float()[:, None]], dim=1)
            else:
                action = torch.cat([arm.sample(), grip.sample()[:, None]], dim=1)
        logprob = arm.log_prob(action[:, :3]).sum(1) + grip.log_prob(action[:, 3])
        entropy = arm.entropy().sum(1) + grip.entropy()
        return action, logprob, entropy, self.critic(h).squeeze(-1)


def to_env(action):
    """Stored [u_x, u_y, u_z, b] -> the env's [clip(u), +1 close / -1 open]."""
    a = action.numpy().astype(np.float32).copy()
    a[:, :3] = np.clip(a[:, :3], -1, 1)
    a[:, 3] = 2 * a[:, 3] - 1
    return a


def docir_images(obs, id_map, interest):
    """[n, views, groups, 4, H, W] uint8 from a batch of raw observations."""
    rows = interest.tolist()
    views = [docir.mask(obs[f"{v}_rgb"], obs[f"{v}_seg"], id_map, rows, "docir", None, "uint8")
             for v in ("base", "wrist")]
    return torch.from_numpy(np.stack(views, axis=1))


def evaluate(agent, cfg, episodes, seed_base, threads):
    """Success over episodes `seed_base + 0 .. episodes-1`, deterministic actions."""
    n = min(10, episodes)
    per_env = -(-episodes // n)
    env = docir.DocirVectorEnv(num_envs=n, threads=threads, **cfg)
    obs, info = env.reset(seed=seed_base)
    done_count = np.zeros(n, int)
    successes = []
    pending = np.zeros(n, bool)  # NEXT_STEP autoreset: this step resets, not a transition
    while (done_count < per_env).any():
        with torch.no_grad():
            a, *_ = agent.act(docir_images(obs, env.id_map, info["interest"]),
                              torch.from_numpy(obs["proprio"]), deterministic=True)
        obs, _, term, trunc, info = env.step(to_env(a))
        for i in np.flatnonzero((term | trunc) & ~pending):
            if done_count[i] < per_env:
                k = int(done_count[i]) * n + i
                if k < episodes:
                    successes.append(bool(info["success"][i]))
                done_count[i] += 1
        pending = term | trunc
    return float(np.mean(successes))


def main():
    args = parse_args()
    os.makedirs(args.out, exist_ok=True)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    cfg = dict(task=args.task, target=args.target, cubes=args.cubes, plates=args.plates)
    envs = docir.DocirVectorEnv(num_envs=args.num_envs, threads=args.threads,
                                autoreset_mode=AutoresetMode.SAME_STEP, **cfg)
    agent = Agent()
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)
    batch_size = args.num_envs * args.num_steps
    minibatch_size = batch_size // args.num_minibatches
    iterations = args.total_timesteps // batch_size

    n, t_len = args.num_envs, args.num_steps
    size = envs.config["height"]
    images = torch.zeros((t_len, n, 2, 3, 4, size, size), dtype=torch.uint8)
    proprios = torch.zeros((t_len, n, docir.PROPRIO_DIM))
    actions = torch.zeros((t_len, n, 4))
    logprobs = torch.zeros((t_len, n))
    rewards = torch.zeros((t_len, n))
    dones = torch.zeros((t_len, n))
    values = torch.zeros((t_len, n))

    log = open(os.path.join(args.out, "metrics.csv"), "w", newline="")
    writer = csv.writer(log)
    writer.writerow(["step", "wall_s", "kind", "value"])
    obs, info = envs.reset(seed=args.seed)
    next_images = docir_images(obs, envs.id_map, info["interest"])
    next_proprio = torch.from_numpy(obs["proprio"])
    start, step, next_eval, best = time.time(), 0, args.eval_every, (-1.0, 0)
    episode_success = []
    for it in range(iterations):
        lr = (1.0 - it / iterations) * args.learning_rate
        optimizer.param_groups[0]["lr"] = lr
        for t in range(t_len):
            step += n
            images[t], proprios[t] = next_images, next_proprio
            with torch.no_grad():
                action, logprob, _, value = agent.act(next_images, next_proprio)
            actions[t], logprobs[t], values[t] = action, logprob, value
            obs, reward, term, trunc, info = envs.step(to_env(action))
            reward = torch.from_numpy(reward.astype(np.float32))
            # Bootstrap: truncation with the value of the last observation, success as
            # absorbing; failure terminations end with their reward.
            success = torch.from_numpy(info["success"] & term)
            reward = torch.where(success, reward / (1 - args.gamma), reward)
            idx = np.flatnonzero(trunc & ~term)
            if idx.size:
                last = {k: np.stack([info["final_obs"][i][k] for i in idx])
                        for k in ("base_rgb", "base_seg", "wrist_rgb", "wrist_seg", "proprio")}
                interest = np.array([info["final_info"][i]["interest"] for i in idx])
                with torch.no_grad():
                    v = agent.value(docir_images(last, envs.id_map, interest),
                                    torch.from_numpy(last["proprio"]))
                reward[idx] += args.gamma * v
            rewards[t] = reward
            dones[t] = torch.from_numpy(term | trunc).float()
            for i in np.flatnonzero(term | trunc):
                episode_success.append(bool(info["success"][i]))
            next_images = docir_images(obs, envs.id_map, info["interest"])
            next_proprio = torch.from_numpy(obs["proprio"])

        with torch.no_grad():
            next_value = agent.value(next_images, next_proprio)
            advantages = torch.zeros_like(rewards)
            last_gae = 0
            for t in reversed(range(t_len)):
                nv = next_value if t == t_len - 1 else values[t + 1]
                nonterminal = 1.0 - dones[t]
                delta = rewards[t] + args.gamma * nv * nonterminal - values[t]
                advantages[t] = last_gae = delta + args.gamma * args.gae_lambda * nonterminal * last_gae
            returns = advantages + values

        b_images = images.reshape(batch_size, 2, 3, 4, size, size)
        b_proprio, b_actions = proprios.reshape(batch_size, -1), actions.reshape(batch_size, 4)
        b_logprobs, b_adv = logprobs.reshape(-1), advantages.reshape(-1)
        b_returns = returns.reshape(-1)
        order = np.arange(batch_size)
        for epoch in range(args.update_epochs):
            np.random.shuffle(order)
            stop = False
            for s in range(0, batch_size, minibatch_size):
                mb = order[s:s + minibatch_size]
                _, newlogprob, entropy, newvalue = agent.act(b_images[mb], b_proprio[mb], b_actions[mb])
                logratio = newlogprob - b_logprobs[mb]
                ratio = logratio.exp()
                with torch.no_grad():
                    approx_kl = ((ratio - 1) - logratio).mean()
                adv = b_adv[mb]
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                pg_loss = torch.max(-adv * ratio, -adv * ratio.clamp(1 - args.clip_coef, 1 + args.clip_coef)).mean()
                v_loss = 0.5 * ((newvalue - b_returns[mb]) ** 2).mean()
                loss = pg_loss + args.vf_coef * v_loss
                optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                optimizer.step()
                if args.target_kl is not None and approx_kl > args.target_kl:
                    stop = True
                    break
            if stop:
                break

        wall = time.time() - start
        train_success = float(np.mean(episode_success[-100:])) if episode_success else 0.0
        writer.writerow([step, round(wall, 2), "train_success", round(train_success, 4)])
        print(f"step {step:>7} | {step / wall:6.0f} env steps/s | train success {train_success:.2f} "
              f"| v_loss {v_loss.item():.3f}", flush=True)
        if step >= next_eval or it == iterations - 1:
            next_eval += args.eval_every
            sel = evaluate(agent, cfg, args.eval_episodes, SELECTION_SEED_BASE, args.threads)
            writer.writerow([step, round(time.time() - start, 2), "selection_success", sel])
            print(f"step {step:>7} | selection success {sel:.2f} ({args.eval_episodes} episodes)", flush=True)
            if sel >= best[0]:
                best = (sel, step)
                torch.save(agent.state_dict(), os.path.join(args.out, "best.pt"))
        log.flush()

    agent.load_state_dict(torch.load(os.path.join(args.out, "best.pt")))
    test = evaluate(agent, cfg, args.test_episodes, TEST_SEED_BASE, args.threads)
    wall = time.time() - start
    writer.writerow([step, round(wall, 2), "test_success", test])
    log.close()
    print(json.dumps({"env_steps": step, "wall_s": round(wall, 1), "env_steps_per_s": round(step / wall, 1),
                      "best_step": best[1], "best_selection_success": best[0], "test_success": test,
                      "test_episodes": args.test_episodes, "threads": args.threads, "seed": args.seed, **cfg}))


if __name__ == "__main__":
    main()
