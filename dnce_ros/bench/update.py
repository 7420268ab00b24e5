"""
``dnce bench update``: updates/s of every algorithm beside a literal Alg. 1, in one run.

Each entry is one critic + actor update at Table 1 sizes (batch 256, h = 21, (256, 256) MLPs,
repr_dim 64) on fetch_reach dimensions (state/goal 10, action 4), from batches sampled
beforehand out of a synthetic replay (sampling is not timed). Entries are timed in
interleaved rounds so that drift in the machine's load hits all of them alike; the figure is
the median over rounds. ``updates_per_s.dnce`` is the update that ``dnce train --algo dnce``
runs by default here (``dnce_update`` gives its precision, compile setting and own-bin kernel).

FLOPs per update are counted by ``torch.utils.flop_counter`` (the matrix products actually
executed, forward and backward); ``dnce_update.gflop_needed`` counts those that the equations
need (``needed_flops``). ``ratios.dnce_vs_gemm`` is the DNCE update's needed GFLOP/s over the
rate of one GEMM of the last layer's shape (256x256x1344) at the fastest precision this CPU
multiplies natively (bf16 with AVX512_BF16 or AMX, else fp32): the update's physical limit.
``ratios.dnce_vs_cnce`` is CNCE's updates/s over DNCE's, both through the same engine and
settings, beside the ratio of their FLOPs. Every ratio divides figures of this one run;
``cpu`` names the model and the flags that pick the kernels.

Seed batching (``training.engine``): the batched DNCE update of K = 1 and K seeds
(``seeds``, default 5) in fp32 and bf16, timed in the same rounds; one batched call advances
every seed by one update, so its calls/s are the per-seed updates/s, and
``ratios.per_seed_speedup_k5`` divides the best of them by the single agent's fp32 DNCE
updates/s. ``gemm_bf16`` is the bf16 rate of the update's largest GEMM shape, stacked for K
seeds, the limit of the bf16 update. ``k5_batched_<precision>_vs_one_by_one_fp32`` (and the
``cnce_`` one) compare K seeds in one batched call with the same K single agents updated one
after another: the figure behind ``engine_checks.batching_pays``. The image DNCE update
(fetch_reach_image sizes: Atari CNN, 64x64x3 states and goals) runs in fp32 and with bf16
convolutions.

Run: ``python -m dnce_ros.bench.update [--threads 1]`` (prints a table, then one JSON line,
ratios first); ``run_update_bench()`` returns the same figures as a dict.
"""
from __future__ import annotations

import dataclasses
import itertools
import json
import os
import platform
import statistics
import time

import numpy as np
import torch
from torch.nn import functional as F
from torch.utils.flop_counter import FlopCounterMode

from sim_bridge.tasks import get_spec
from training import algorithms, engine_checks, quantities
from training.engine import Engine
from training.agent import Agent, frozen, pick_device
from training.config import TrainConfig
from training.networks import DistributionalCritic, TanhGaussianActor
from training.replay import EpisodeReplay

# Ratio: (bound, direction). The DNCE update against the literal Alg. 1 and against its
# physical limit here (one GEMM of the last layer's shape at the CPU's fastest native
# precision), and the cost that temporal consistency adds to it.
TARGETS = {'dnce_vs_literal': (5.0, '>='), 'dnce_vs_gemm': (0.35, '>='),
           'dnce_tc_overhead': (0.4, '<='), 'dnce_tc1_overhead': (0.4, '<='),
           'per_seed_speedup_k5': (2.0, '>=')}
CPU_FLAGS = ('avx2', 'fma', 'avx512f', 'avx512_bf16', 'amx_tile', 'amx_bf16')


def cpu_info() -> dict:
    """Read the CPU's model and the flags that decide its GEMM kernels (/proc/cpuinfo)."""
    fields = {}
    try:
        with open('/proc/cpuinfo') as f:
            for line in f:
                key, _, value = line.partition(':')
                fields.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    flags = set(fields.get('flags', '').split())
    return {'model': fields.get('model name', platform.processor() or 'unknown'),
            'flags': {flag: flag in flags for flag in CPU_FLAGS}, 'cores': os.cpu_count()}


def needed_flops(config: TrainConfig, spec) -> int:
    """
    Count the FLOPs of one DNCE update that the equations need (Alg. 1, Eq. 3, Eq. 12).

    Critic: both encoders, but of the sa head only row i's own bin H_i (d outputs), and the
    own-bin products; backward, weight and input gradients but no input gradient of a first
    layer (the batch needs none). Actor: its MLP forward and back; the critic at its actions,
    forward (sa and goal encoders, all h bins: log Q sums them) and back to the actions only.
    """
    b, d, h = config.batch_size, config.repr_dim, config.bins
    widths = list(config.hidden)

    def layers(n_in, n_out):
        return list(zip([n_in, *widths], [*widths, n_out]))

    def gemm(pairs):
        return sum(2 * b * i * o for i, o in pairs)

    sa = layers(spec.state_dim + spec.action_dim, h * d)
    g = layers(spec.state_dim, h * d)
    actor = layers(spec.obs_dim, 2 * spec.action_dim)
    sa_own = sa[:-1] + [(widths[-1], d)]
    critic = (3 * gemm(sa_own) - gemm(sa_own[:1]) + 3 * gemm(g) - gemm(g[:1])
              + 3 * 2 * b * b * d)
    actor_step = (3 * gemm(actor) - gemm(actor[:1]) + gemm(g) + 2 * gemm(sa)
                  + 3 * 2 * b * h * d)
    return critic + actor_step


class LiteralAlg1:
    """
    Alg. 1 transcribed literally, as a speed reference.

    The critic forms the (B, B, h) logits and a full BCE against one-hot labels on the
    diagonal; the actor forms the (B, B, h) classifier again, Q = sum(gamma^k exp(logits)),
    loss -Q.mean(). Same networks, optimizers and goal swapping as ``Agent``.
    """

    def __init__(self, spec, config: TrainConfig, device: torch.device):
        self.config, self.device, self.spec = config, device, spec
        self.actor = TanhGaussianActor(spec.obs_dim, spec.action_dim, config.hidden).to(device)
        self.critic = DistributionalCritic(spec.state_dim, spec.action_dim, spec.state_dim,
                                           config.bins, config.repr_dim, config.hidden).to(device)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(),
                                                lr=config.learning_rate, fused=True)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(),
                                                 lr=config.learning_rate, fused=True)

    def update(self, batch):
        cfg, h = self.config, self.config.bins
        to = {k: torch.as_tensor(v, device=self.device) for k, v in batch.items()}
        state, action = to['state'], to['action']
        goal = torch.as_tensor(self.spec.goal_from_state(batch['future_state']),
                               device=self.device)
        dt = quantities.bin_of_offset(to['offset'], h)

        logits = self.critic(state, action, goal)  # (batch_size, batch_size, h)
        eye = torch.eye(len(dt), device=self.device)
        labels = eye[:, :, None] * F.one_hot(dt, h).to(logits.dtype)[:, None, :]
        critic_loss = F.binary_cross_entropy_with_logits(logits, labels)
        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_optimizer.step()

        swap = (torch.rand(len(dt)) < cfg.actor_random_goal_ratio).to(self.device)
        goal = torch.where(swap[:, None], goal.roll(1, dims=0), goal)
        new_action, _ = self.actor.sample(torch.cat([state, goal], dim=-1))
        with frozen(self.critic):
            logits = self.critic(state, new_action, goal)  # (batch_size, batch_size, h)
        discount = cfg.gamma ** torch.arange(h, device=self.device, dtype=logits.dtype)
        q = (discount * logits.exp()).sum(-1)  # (batch_size, batch_size)
        actor_loss = -q.mean()
        self.actor_optimizer.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_optimizer.step()
        return {'critic_loss': critic_loss.item(), 'actor_loss': actor_loss.item()}


def _synthetic_replay(spec, rng, episodes: int = 300, steps: int = 50) -> EpisodeReplay:
    replay = EpisodeReplay(spec.state_dim, spec.action_dim, episodes * (steps + 1))
    for _ in range(episodes):
        states = np.cumsum(rng.normal(0, 0.05, (steps + 1, spec.state_dim)), 0)
        replay.add_episode(states.astype(np.float32),
                           rng.uniform(-1, 1, (steps, spec.action_dim)).astype(np.float32))
    return replay


def _config(algo: str, batch_size: int) -> TrainConfig:
    consistency = bool(algorithms.get(algo).consistency)
    config = TrainConfig(algo=algo, batch_size=batch_size,
                         consistency_weight=1.0 if consistency else 0.0)
    config.validate()
    return config


def _sync(device):
    if device.type == 'cuda':
        torch.cuda.synchronize()


def _rate(step, seconds: float, device) -> float:
    """Measure calls of ``step`` per second over at least ``seconds`` (and at least 2 calls)."""
    calls, start = 0, time.perf_counter()
    while True:
        step()
        calls += 1
        _sync(device)
        elapsed = time.perf_counter() - start
        if calls >= 2 and elapsed >= seconds:
            return calls / elapsed


def run_update_bench(batch_size: int = 256, seconds: float = 1.0, rounds: int = 3,
                     algos: tuple[str, ...] | None = None, device: str | None = None,
                     threads: int | None = None, matmul_size: int = 2048,
                     show: bool = True, seeds: int = 5, image: bool = True) -> dict:
    """
    Measure and print; returns the figures, ratios first (see module docstring).

    ``threads`` sets torch's intra-op threads for the run (default: leave as is); on a
    machine that is busy with other work, 1 thread gives far steadier figures.
    """
    saved_threads = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        return _bench(batch_size, seconds, rounds, algos, pick_device(device), matmul_size,
                      show, seeds, image)
    finally:
        torch.set_num_threads(saved_threads)


class _Batched:
    """K seeds' agents updated by one ``Engine`` (one call: one update per seed)."""

    def __init__(self, spec, config, device, seeds: int, precision: str):
        agents = []
        for seed in range(seeds):
            torch.manual_seed(seed)
            agents.append(Agent(spec, config, device, torch.Generator().manual_seed(seed)))
        self.engine = Engine(agents, precision)
        self.seeds = seeds

    def update(self, batches):
        return self.engine.update(batches)


def _image_replay(spec, rng, episodes: int = 24, steps: int = 50) -> EpisodeReplay:
    replay = EpisodeReplay(spec.state_dim, spec.action_dim, episodes * (steps + 1), np.uint8)
    for _ in range(episodes):
        replay.add_episode(rng.integers(0, 256, (steps + 1, spec.state_dim), dtype=np.uint8),
                           rng.uniform(-1, 1, (steps, spec.action_dim)).astype(np.float32))
    return replay


def _bench(batch_size, seconds, rounds, algos, dev, matmul_size, show, seeds=5,
           image=True) -> dict:
    spec = get_spec('fetch_reach')
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    replay = _synthetic_replay(spec, rng)
    names = list(dict.fromkeys(['dnce', *(algos or algorithms.ALGORITHMS)]))
    runners = {name: Agent(spec, _config(name, batch_size), dev) for name in names}
    runners['literal_alg1'] = LiteralAlg1(spec, _config('dnce', batch_size), dev)
    bf16 = engine_checks.bf16_supported(dev)
    precisions = ('fp32', 'bf16') if bf16 else ('fp32',)
    for k in dict.fromkeys((1, seeds)):
        for precision in precisions:
            runners[f'dnce_k{k}_{precision}'] = _Batched(spec, _config('dnce', batch_size), dev,
                                                         k, precision)
    if 'cnce' in names:  # the other family the engine batches
        runners[f'cnce_k{seeds}_fp32'] = _Batched(spec, _config('cnce', batch_size), dev,
                                                  seeds, 'fp32')
    if 'dnce_tc' in names:  # what `dnce train --algo dnce_tc` runs
        for precision in precisions:
            runners[f'dnce_tc_k1_{precision}'] = _Batched(spec, _config('dnce_tc', batch_size),
                                                          dev, 1, precision)
    image_spec = get_spec('fetch_reach_image')
    if image:
        for precision in precisions:
            config = dataclasses.replace(_config('dnce', batch_size), task=image_spec.name,
                                         precision=precision)
            torch.manual_seed(0)
            runners[f'dnce_image_{precision}'] = Agent(image_spec, config, dev)
        image_replay = _image_replay(image_spec, rng)
    batches = {}
    for name, runner in runners.items():
        if isinstance(runner, _Batched):
            batches[name] = [[runner.engine.agents[0].sample_batch(replay, rng)
                              for _ in range(runner.seeds)] for _ in range(4)]
        elif name.startswith('dnce_image'):
            batches[name] = [runner.sample_batch(image_replay, rng) for _ in range(2)]
        elif isinstance(runner, Agent):
            batches[name] = [runner.sample_batch(replay, rng) for _ in range(4)]
        else:
            batches[name] = [replay.sample(batch_size, 0.99, rng) for _ in range(4)]

    flops = {}
    for name, runner in runners.items():
        for batch in batches[name][:2]:  # warm up allocator and kernels
            runner.update(batch)
        with FlopCounterMode(display=False) as counter:
            runner.update(batches[name][0])
        flops[name] = counter.get_total_flops()

    # The dense-matmul reference, and a GEMM the shape of the encoders' last layer.
    size, config = matmul_size, TrainConfig()
    a, b = (torch.randn(size, size, device=dev) for _ in range(2))
    width, out = config.hidden[-1], config.bins * config.repr_dim
    x, w = torch.randn(batch_size, width, device=dev), torch.randn(width, out, device=dev)
    a16, b16 = a.bfloat16(), b.bfloat16()
    # The update's largest GEMM (the encoders' last layer), stacked as the batched critic
    # runs it for K seeds (2K members), in bf16.
    xs = torch.randn(2 * seeds, batch_size, width, device=dev, dtype=torch.bfloat16)
    ws = torch.randn(2 * seeds, width, out, device=dev, dtype=torch.bfloat16)
    # The limit of the update here: one GEMM of the last layer's shape at the fastest
    # precision this CPU multiplies natively.
    native = 'bf16' if engine_checks.bf16_native(dev) else 'fp32'
    x_native, w_native = (x.bfloat16(), w.bfloat16()) if native == 'bf16' else (x, w)
    references = ['matmul', 'gemm', 'gemm_native'] + (['matmul_bf16', 'gemm_bf16'] if bf16
                                                      else [])
    rates: dict[str, list[float]] = {name: [] for name in [*runners, *references]}
    for _ in range(rounds):  # interleaved, so load drift hits every entry alike
        for name, runner in runners.items():
            cycle = itertools.cycle(batches[name])
            rates[name].append(_rate(lambda: runner.update(next(cycle)), seconds, dev))
        rates['matmul'].append(_rate(lambda: a @ b, seconds / 2, dev) * 2 * size ** 3 / 1e9)
        rates['gemm'].append(_rate(lambda: x @ w, seconds / 2, dev)
                             * 2 * batch_size * width * out / 1e9)
        rates['gemm_native'].append(_rate(lambda: x_native @ w_native, seconds / 2, dev)
                                    * 2 * batch_size * width * out / 1e9)
        if bf16:
            rates['matmul_bf16'].append(_rate(lambda: a16 @ b16, seconds / 2, dev)
                                        * 2 * size ** 3 / 1e9)
            rates['gemm_bf16'].append(_rate(lambda: torch.bmm(xs, ws), seconds / 2, dev)
                                      * 2 * 2 * seeds * batch_size * width * out / 1e9)
    median = {name: statistics.median(values) for name, values in rates.items()}
    updates = {name: median[name] for name in runners}
    gflops = {name: updates[name] * flops[name] / 1e9 for name in runners}
    matmul = median['matmul']
    needed = needed_flops(runners['dnce'].config, spec)
    ratios = {'dnce_vs_literal': updates['dnce'] / updates['literal_alg1'],
              'dnce_vs_gemm': updates['dnce'] * needed / 1e9 / median['gemm_native'],
              'dnce_vs_matmul': gflops['dnce'] / matmul}
    if 'cnce' in updates:  # both through the engine, at the same settings
        ratios['dnce_vs_cnce'] = updates['cnce'] / updates['dnce']
        ratios['dnce_vs_cnce_flops'] = flops['dnce'] / flops['cnce']
    for name in ('dnce_tc', 'dnce_tc1'):
        if name in updates:
            ratios[f'{name}_overhead'] = updates['dnce'] / updates[name] - 1.0
    batched = {p: updates[f'dnce_k{seeds}_{p}'] for p in precisions}
    best = max(batched, key=batched.get)
    ratios[f'per_seed_speedup_k{seeds}'] = batched[best] / updates['dnce']
    ratios[f'k{seeds}_bf16_vs_fp32'] = (batched['bf16'] / batched['fp32'] if bf16
                                        else float('nan'))
    ratios['k1_engine_vs_agent'] = updates['dnce_k1_fp32'] / updates['dnce']
    # The choice of engine_checks.batching_pays: K seeds in one batched call against the same K
    # agents updated one after another (seed-updates per second, > 1: batching wins).
    for p in precisions:
        ratios[f'k{seeds}_batched_{p}_vs_one_by_one_fp32'] = (
            seeds * updates[f'dnce_k{seeds}_{p}'] / updates['dnce'])
    if f'cnce_k{seeds}_fp32' in updates:
        ratios[f'cnce_k{seeds}_batched_fp32_vs_one_by_one_fp32'] = (
            seeds * updates[f'cnce_k{seeds}_fp32'] / updates['cnce'])
    if 'dnce_tc' in updates:
        tc_best = max(precisions, key=lambda p: updates[f'dnce_tc_k1_{p}'])
        ratios['tc_engine_vs_agent'] = updates[f'dnce_tc_k1_{tc_best}'] / updates['dnce_tc']
    if image:
        image_rates = {p: updates[f'dnce_image_{p}'] for p in precisions}
        ratios['image_bf16_vs_fp32'] = (image_rates['bf16'] / image_rates['fp32'] if bf16
                                        else float('nan'))
    met = {k: (v >= TARGETS[k][0]) if TARGETS[k][1] == '>=' else (v <= TARGETS[k][0])
           for k, v in ratios.items() if k in TARGETS}
    engine = runners['dnce'].engine
    result = {
        'ratios': {k: round(v, 3) for k, v in ratios.items()},
        'cpu': cpu_info(),
        'dnce_update': {'precision': engine.precision, 'compile': engine.compiled,
                        'own_bin': engine.own_bin, 'gflop_needed': round(needed / 1e9, 3)},
        'targets': {k: f'{op} {bound}' for k, (bound, op) in TARGETS.items()},
        'targets_met': met,
        'updates_per_s': {k: round(v, 2) for k, v in updates.items()},
        'gflop_per_update': {k: round(v / 1e9, 3) for k, v in flops.items()},
        'achieved_gflops': {k: round(v, 1) for k, v in gflops.items()},
        'matmul_gflops': round(matmul, 1),
        'matmul_gflops_bf16': round(median['matmul_bf16'], 1) if bf16 else None,
        f'gemm_{batch_size}x{width}x{out}_gflops': round(median['gemm'], 1),
        f'gemm_{native}_{batch_size}x{width}x{out}_gflops': round(median['gemm_native'], 1),
        f'gemm_bf16_{2 * seeds}x{batch_size}x{width}x{out}_gflops':
            round(median['gemm_bf16'], 1) if bf16 else None,
        'seeds': seeds, 'best_precision_k': best,
        'seed_updates_per_s': {k: round(v * runners[k].seeds, 2) for k, v in updates.items()
                               if isinstance(runners[k], _Batched)},
        'batch_size': batch_size, 'rounds': rounds, 'device': str(dev),
        'threads': torch.get_num_threads(),
    }
    if show:
        print(f'{"algorithm":<22}{"updates/s":>10}{"GFLOP/upd":>11}{"GFLOP/s":>9}'
              f'{"% matmul":>10}{"x literal":>11}')
        for name in runners:
            reference = median['matmul_bf16'] if name.endswith('bf16') else matmul
            print(f'{name:<22}{updates[name]:>10.1f}{flops[name] / 1e9:>11.3f}'
                  f'{gflops[name]:>9.1f}{100 * gflops[name] / reference:>9.0f}%'
                  f'{updates[name] / updates["literal_alg1"]:>11.2f}')
        print('(batched entries: calls/s = updates/s of each seed; GFLOP of all seeds; % of '
              'the matmul of the same precision)')
        cpu = result['cpu']
        print(f'cpu: {cpu["model"]}, {cpu["cores"]} cores; '
              + ', '.join(f'{k} {"yes" if v else "no"}' for k, v in cpu['flags'].items())
              + f'; DNCE update: {engine.precision}, '
              + f'{"compiled" if engine.compiled else "eager"}, own-bin {engine.own_bin}, '
              + f'{needed / 1e9:.3f} GFLOP needed; {native} GEMM {median["gemm_native"]:.1f}'
              + ' GFLOP/s')
        print(f'dense {size}^3 matmul: {matmul:.1f} GFLOP/s fp32'
              + (f', {median["matmul_bf16"]:.1f} bf16' if bf16 else '')
              + f'; {batch_size}x{width}x{out} GEMM: {median["gemm"]:.1f} GFLOP/s'
              + (f'; bf16 at the batched shape {median["gemm_bf16"]:.1f}' if bf16 else '')
              + f'; {torch.get_num_threads()} threads, {dev}')
        print('ratios: ' + ', '.join(
            f'{k} {v:.2f}' + (f' (target {result["targets"][k]}'
                              f'{"" if met[k] else ", MISSED"})' if k in met else '')
            for k, v in ratios.items()))
    return result


def main(argv: list[str] | None = None) -> None:
    import argparse
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0].strip())
    parser.add_argument('--threads', type=int, default=None, help='torch intra-op threads')
    parser.add_argument('--seconds', type=float, default=1.0, help='per entry and round')
    parser.add_argument('--rounds', type=int, default=3)
    parser.add_argument('--device', default=None, help="'cpu', 'cuda' (default: CUDA if any)")
    parser.add_argument('--seeds', type=int, default=5, help='K of the batched entries')
    parser.add_argument('--no-image', action='store_true', help='skip the image updates')
    parser.add_argument('--algos', nargs='+', default=None, help='default: every algorithm')
    args = parser.parse_args(argv)
    print(json.dumps(run_update_bench(seconds=args.seconds, rounds=args.rounds,
                                      device=args.device, threads=args.threads,
                                      seeds=args.seeds, image=not args.no_image,
                                      algos=tuple(args.algos) if args.algos else None)))


if __name__ == '__main__':
    main()
