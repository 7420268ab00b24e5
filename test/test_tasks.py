"""Every task of the registry: gymnasium contract, goals, success, and the paper's toy facts."""
import dataclasses
import os
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from sim_bridge import tasks

EXPECTED_TASKS = ('fetch_reach', 'fetch_push', 'sawyer_push', 'sawyer_bin', 'fetch_reach_image',
                  'fetch_push_image', 'sawyer_push_image', 'maze2d_stochastic', 'toy_trap',
                  'toy_chain')
IMAGE_TASKS = [n for n in EXPECTED_TASKS if n.endswith('_image')]
VECTOR_TASKS = [n for n in EXPECTED_TASKS if n not in IMAGE_TASKS]
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

_ENVS = {}


def env_for(name):
    """One env per task for the whole module: building MuJoCo scenes is the slow part."""
    if name not in _ENVS:
        _ENVS[name] = tasks.make(name)
    return _ENVS[name]


def teardown_module():
    for env in _ENVS.values():
        env.close()


def actions_for(env, n, seed=0):
    space = env.action_space
    space.seed(seed)
    return [space.sample() for _ in range(n)]


# -- registry -------------------------------------------------------------------------------
def test_task_names_in_design_order():
    assert tasks.TASKS == EXPECTED_TASKS
    assert tuple(tasks.SPECS) == EXPECTED_TASKS


def test_unknown_name_lists_valid_tasks():
    for call in (tasks.make, tasks.get_spec):
        with pytest.raises(KeyError) as info:
            call('fetch_rech')
        assert all(name in str(info.value) for name in EXPECTED_TASKS)


def test_specs_import_without_mujoco():
    code = ('import sys; from sim_bridge import tasks; '
            'assert len(tasks.TASKS) == 10; assert "mujoco" not in sys.modules, "mujoco"')
    subprocess.run([sys.executable, '-c', code], check=True, cwd=ROOT,
                   env={**os.environ, 'PYTHONPATH': ROOT})


def test_paper_table_2_sizes():
    sizes = {name: tasks.get_spec(name).obs_shape for name in EXPECTED_TASKS[:7]}
    assert sizes == {'fetch_reach': (20,), 'fetch_push': (50,), 'sawyer_push': (14,),
                     'sawyer_bin': (14,), 'fetch_reach_image': (64, 64, 6),
                     'fetch_push_image': (64, 64, 6), 'sawyer_push_image': (64, 64, 6)}
    assert all(tasks.get_spec(n).action_dim == 4 for n in EXPECTED_TASKS[:7])
    assert [tasks.get_spec(n).episode_steps for n in EXPECTED_TASKS[:7]] == \
        [50, 50, 150, 150, 50, 50, 150]


# -- every task -----------------------------------------------------------------------------
@pytest.mark.parametrize('name', EXPECTED_TASKS)
def test_check_env(name):
    env = env_for(name)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        check_env(env, skip_render_check=True)
    # Infinite bounds of the robots' state vectors are expected; nothing else may warn.
    assert [str(w.message) for w in caught if 'infinity' not in str(w.message)] == []


@pytest.mark.parametrize('name', EXPECTED_TASKS)
def test_spec_dims_match_spaces(name):
    env, spec = env_for(name), tasks.get_spec(name)
    assert env.spec_ is spec
    assert env.observation_space.shape == spec.obs_shape
    obs, _ = env.reset(seed=0)
    assert obs.shape == spec.obs_shape and obs.dtype == env.observation_space.dtype
    assert obs.size == spec.obs_dim == 2 * spec.state_dim
    if spec.discrete_actions:
        assert env.action_space == gym.spaces.Discrete(spec.action_dim)
    else:
        assert env.action_space.shape == (spec.action_dim,)
    assert env.state_vector().shape == (len(spec.state_labels),)
    assert spec.goal_low <= spec.goal_high
    names, positions, velocities = env.joint_states()
    assert len(names) == len(positions) == len(velocities)


@pytest.mark.parametrize('name', EXPECTED_TASKS)
def test_seed_reproducible(name):
    env = env_for(name)
    steps = 4 if name in IMAGE_TASKS else 15
    actions = actions_for(env, steps)

    def rollout(seed):
        obs = [env.reset(seed=seed)[0]]
        obs += [env.step(a)[0] for a in actions]
        return np.stack(obs), env.goal_position

    first, again = rollout(7), rollout(7)
    np.testing.assert_array_equal(first[0], again[0])
    np.testing.assert_array_equal(first[1], again[1])
    if name not in ('toy_trap', 'toy_chain'):  # the toys start and aim identically
        assert not np.array_equal(rollout(8)[0], first[0])


@pytest.mark.parametrize('name', EXPECTED_TASKS)
def test_is_success_on_reset_and_every_step(name):
    env, spec = env_for(name), tasks.get_spec(name)
    _, info = env.reset(seed=1)
    assert isinstance(info['is_success'], bool)
    # Image tasks share GoalTask's episode logic with their state task; a few steps suffice.
    steps = 3 if name in IMAGE_TASKS else spec.episode_steps
    for i, action in enumerate(actions_for(env, steps)):
        _, reward, terminated, truncated, info = env.step(action)
        assert isinstance(info['is_success'], bool)
        assert reward == float(info['is_success']) and info['is_success'] == env.is_success()
        assert not terminated and truncated == (i + 1 == spec.episode_steps)


@pytest.mark.parametrize('name', EXPECTED_TASKS)
def test_sampled_goals_inside_goal_bounds(name):
    env, spec = env_for(name), tasks.get_spec(name)
    low, high = np.array(spec.goal_low), np.array(spec.goal_high)
    n = spec.position_dims
    for seed in range(4 if name in IMAGE_TASKS else 25):
        env.reset(seed=seed)
        goal = env.goal_position
        assert np.all(low[:n] <= goal[:n]) and np.all(goal[:n] <= high[:n]), (seed, goal)
        assert spec.goal_position_problem(goal) is None


@pytest.mark.parametrize('name', EXPECTED_TASKS)
def test_success_when_goal_point_is_at_goal(name):
    env = env_for(name)
    env.reset(seed=2)
    env.place_goal_point(env.goal_position)
    assert env.is_success(), env.goal_distance()
    # And a goal commanded where the goal point already is counts as reached at once.
    _, info = env.reset(seed=3)
    _, info = env.reset(seed=3, options={'goal_position': env.goal_point_position()})
    assert info['is_success']


@pytest.mark.parametrize('name', VECTOR_TASKS)
def test_a_relabelled_goal_is_the_future_state_and_reads_like_a_commanded_one(name):
    env, spec = env_for(name), tasks.get_spec(name)
    obs, _ = env.reset(seed=4)
    # The goal half of an observation is the spec's goal for the commanded position.
    np.testing.assert_allclose(obs[spec.state_dim:], spec.goal_from_position(env.goal_position))
    for action in actions_for(env, 3, 4):
        obs, *_ = env.step(action)
    state = env.state_vector()
    relabelled = spec.goal_from_state(state)
    # The relabelled components are the state's own, the rest the template's.
    idx = list(spec.relabel_indices)
    np.testing.assert_array_equal(relabelled[idx], state[idx])
    rest = np.setdiff1d(np.arange(spec.state_dim), idx)
    np.testing.assert_array_equal(relabelled[rest], np.asarray(spec.goal_template)[rest])
    # Read back, it commands where the goal point is, as the commanded goal for that point does.
    point = env.goal_point_position()[:spec.position_dims]
    np.testing.assert_allclose(spec.goal_point_of(relabelled), point, atol=1e-12)
    commanded = spec.goal_from_position(env.goal_point_position())
    np.testing.assert_allclose(spec.goal_point_of(commanded), point, atol=1e-12)
    assert spec.goal_reached(relabelled, commanded)
    # Batched float32 states, as the replay stores them.
    batch = np.stack([state, state]).astype(np.float32)
    out = spec.goal_from_state(batch)
    assert out.shape == batch.shape and out.dtype == np.float32
    np.testing.assert_allclose(out[1], relabelled, atol=1e-6)


@pytest.mark.parametrize('name', ['fetch_push', 'sawyer_push', 'sawyer_bin'])
def test_manipulation_goals_relabel_the_whole_future_state(name):
    # The official code's obs_to_goal_2d(future_obs, 0, -1): gripper, object, velocities.
    env, spec = env_for(name), tasks.get_spec(name)
    env.reset(seed=7)
    for action in actions_for(env, 5, 7):
        env.step(action)
    state = env.state_vector()
    np.testing.assert_array_equal(spec.goal_from_state(state), state)
    # The commanded goal differs from a future state only where the template is written:
    # the gripper commanded to the target (sawyer_bin: 3 cm above it).
    offset = np.asarray(spec.goal_offset[:3]) if spec.goal_offset else 0.0
    np.testing.assert_allclose(spec.goal_from_position(env.goal_position)[:3],
                               env.goal_position + offset)


def test_a_spec_whose_goal_point_cannot_be_read_back_is_refused():
    spec = tasks.get_spec('sawyer_bin')
    with pytest.raises(ValueError, match='goal_offset must be zero at the goal point'):
        dataclasses.replace(spec, goal_offset=(0.0,) * 6 + (0.03,))
    with pytest.raises(ValueError, match='must be relabelled from the state'):
        dataclasses.replace(tasks.get_spec('fetch_push'), relabel_indices=(0, 1, 2))


@pytest.mark.parametrize('name', VECTOR_TASKS)
def test_goal_reached_on_goal_halves_is_the_envs_success_rule(name):
    # The reward of TD3 + HER: success of a relabelled state for a goal, without the env.
    env, spec = env_for(name), tasks.get_spec(name)
    states, goals, successes = [], [], []
    for seed in range(3):
        obs, info = env.reset(seed=seed)
        if seed == 2:  # a goal at the goal point: reached from the start
            obs, info = env.reset(seed=seed, options={'goal_position': env.goal_point_position()})
        for action in [None] + actions_for(env, 10, seed):
            if action is not None:
                obs, _, _, _, info = env.step(action)
            states.append(obs[:spec.state_dim])
            goals.append(obs[spec.state_dim:])
            successes.append(info['is_success'])
    reached = spec.goal_reached(spec.goal_from_state(np.array(states)), np.array(goals))
    np.testing.assert_array_equal(reached, successes)
    assert any(successes)
    # The goal point of a commanded goal half is the commanded position.
    position = env.goal_point_position()
    n = spec.position_dims
    np.testing.assert_allclose(spec.goal_point_of(spec.goal_from_position(position)),
                               position[:n], atol=1e-12)


def test_goal_reached_by_hand_with_the_goal_offset_and_one_hot_states():
    # sawyer_bin commands the hand 3 cm above the block: the rule still compares the block.
    spec = tasks.get_spec('sawyer_bin')
    goal = spec.goal_from_position([0.1, 0.7, 0.05])
    state = np.array([[0.0, 0.0, 0.0, 1.0, 0.1, 0.7, 0.09],    # block 4 cm off: reached
                      [0.1, 0.7, 0.05, 1.0, 0.1, 0.7, 0.11]])  # 6 cm off (hand at goal): not
    assert spec.goal_reached(spec.goal_from_state(state), goal).tolist() == [True, False]
    trap = tasks.get_spec('toy_trap')
    one_hot = np.eye(4)
    reached = trap.goal_reached(one_hot, one_hot[[3, 1, 2, 3]])
    assert reached.tolist() == [False, True, True, True]
    with pytest.raises(ValueError, match='image goal'):
        tasks.get_spec('fetch_reach_image').goal_point_of(np.zeros(64 * 64 * 3))


def test_official_goal_layouts():
    push = tasks.get_spec('fetch_push').goal_from_position([1.3, 0.7, 0.42])
    assert push[:6].tolist() == [1.3, 0.7, 0.42] * 2 and not push[6:].any()
    sawyer = tasks.get_spec('sawyer_push').goal_from_position([0.1, 0.6, 0.02])
    np.testing.assert_allclose(sawyer, [0.1, 0.6, 0.02, 0.1, 0.6, 0.02, 0.5])
    bin_goal = tasks.get_spec('sawyer_bin').goal_from_position([0.1, 0.7, 0.05])
    np.testing.assert_allclose(bin_goal, [0.1, 0.7, 0.08, 0.4, 0.1, 0.7, 0.05])
    maze = tasks.get_spec('maze2d_stochastic')
    np.testing.assert_allclose(maze.goal_from_position([3.5, 7.5, 0.0]), [3.5, 7.5])
    assert maze.goal_position_problem([3.5, 7.5, 9.0]) is None  # planar: z is ignored
    assert 'outside' in maze.goal_position_problem([12.0, 1.0, 0.0])
    trap = tasks.get_spec('toy_trap')
    assert trap.goal_from_position([2.0, 0.0, 0.0]).tolist() == [0, 0, 0, 1]
    assert 'not at a state' in trap.goal_position_problem([0.5, 0.5, 0.0])


# -- image tasks ----------------------------------------------------------------------------
@pytest.mark.parametrize('name', IMAGE_TASKS)
def test_image_observation_and_goal_render(name):
    env, spec = env_for(name), tasks.get_spec(name)
    obs, _ = env.reset(seed=5)
    assert obs.shape == (64, 64, 6) and obs.dtype == np.uint8
    state_image, goal_image = obs[..., :3], obs[..., 3:]
    np.testing.assert_array_equal(goal_image, env.goal_image)
    assert not np.array_equal(state_image, goal_image)
    # The goal render shows the goal point at the goal: a success state.
    assert env.goal_render_error < spec.success_threshold
    # Rendering the goal left the simulation untouched.
    np.testing.assert_array_equal(env.render_state(), state_image)
    assert spec.goal_from_state(state_image) is not state_image
    np.testing.assert_array_equal(spec.goal_from_state(state_image), state_image)
    with pytest.raises(ValueError, match='render'):
        spec.goal_from_position(env.goal_position)


@pytest.mark.parametrize('name', IMAGE_TASKS)
def test_image_task_follows_its_state_task(name):
    image_env = env_for(name)
    vector_env = env_for(tasks.get_spec(name).vector_task)
    obs, _ = vector_env.reset(seed=6)
    image_env.reset(seed=6)
    np.testing.assert_array_equal(image_env.goal_position, vector_env.goal_position)
    for action in actions_for(vector_env, 5):
        obs, *_ = vector_env.step(action)
        image_env.step(action)
        np.testing.assert_array_equal(image_env.state_vector(), obs[:vector_env.spec_.state_dim])


def test_rendering_failure_names_mujoco_gl(monkeypatch):
    from sim_bridge import images

    def no_gl(self, *args, **kwargs):
        raise RuntimeError('eglInitialize failed')
    monkeypatch.setattr(images.mujoco.Renderer, '__init__', no_gl)
    with pytest.raises(images.RenderingUnavailable) as info:
        tasks.make('fetch_reach_image')
    assert 'MUJOCO_GL=egl' in str(info.value) and 'EGL' in str(info.value)


def test_rendering_without_display_is_one_clear_error():
    code = ('from sim_bridge import tasks\n'
            'try:\n    tasks.make("fetch_reach_image")\n'
            'except RuntimeError as e:\n    print("ERROR", type(e).__name__, e)\n')
    env = {k: v for k, v in os.environ.items() if k not in ('DISPLAY', 'WAYLAND_DISPLAY')}
    env.update(PYTHONPATH=ROOT, MUJOCO_GL='glfw')
    run = subprocess.run([sys.executable, '-W', 'ignore', '-c', code], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=60)
    if 'ERROR' not in run.stdout:
        pytest.skip('glfw found a display here')
    assert 'RenderingUnavailable' in run.stdout and 'MUJOCO_GL' in run.stdout
    assert 'Traceback' not in run.stderr


# -- toy MDPs (paper Fig. 1) ----------------------------------------------------------------
@pytest.mark.parametrize('name', ['toy_trap', 'toy_chain'])
@pytest.mark.parametrize('p', [0.0, 0.1, 0.5, 0.9, 1.0])
def test_toy_transition_rows_sum_to_one(name, p):
    table = tasks.make(name, p=p).transition_matrix
    assert table.shape == {'toy_trap': (4, 2, 4), 'toy_chain': (6, 1, 6)}[name]
    np.testing.assert_allclose(table.sum(axis=-1), 1.0)
    assert (table >= 0).all()


@pytest.mark.parametrize('p', [0.05, 0.1, 0.5])
def test_toy_trap_matches_fig_1a(p):
    gamma = 0.99
    env = tasks.make('toy_trap', p=p, gamma=gamma)
    table = env.transition_matrix
    assert table[0, 0, 3] == p and table[0, 0, 2] == 1 - p  # a1: goal 4 or trap 3
    assert table[0, 1, 1] == 1 and (table[1, :, 3] == 1).all()  # a2: 1 -> 2 -> 4
    assert (table[2, :, 2] == 1).all() and (table[3, :, 3] == 1).all()  # absorbing
    # MC distances ignore p (Proposition 1): a1 always looks shorter.
    assert env.mc_distance(0, 3, first_action=0) == pytest.approx(1.0)
    assert env.mc_distance(0, 3, first_action=1) == pytest.approx(2.0)
    q = env.optimal_q(goal=3)
    assert q[0, 0] == pytest.approx(-(1 - gamma * p) / (1 - gamma), rel=1e-9)
    assert q[0, 1] == pytest.approx(-(1 + gamma), rel=1e-9)
    assert q[0].argmax() == (1 if p < gamma else 0)


def test_toy_trap_samples_its_table():
    env = tasks.make('toy_trap', p=0.3)
    env.reset(seed=0)
    outcomes = []
    for _ in range(3000):
        env.reset()
        obs, _, _, _, info = env.step(0)
        outcomes.append(int(np.argmax(obs[:4])))
        assert info['is_success'] == (outcomes[-1] == 3)
    assert set(outcomes) == {2, 3}
    assert np.mean(np.array(outcomes) == 3) == pytest.approx(0.3, abs=0.03)
    env.reset()
    assert env.step(np.array([0.1, 0.9]))[0][1] == 1  # score vectors pick their argmax: a2
    with pytest.raises(ValueError):
        env.step(2)


@pytest.mark.parametrize('p', [0.0, 0.1, 0.5, 0.9])
def test_toy_chain_violates_triangle_inequality(p):
    env = tasks.make('toy_chain', p=p)
    d = env.mc_distance
    assert d(2, 3) == d(3, 5) == 1.0
    if p > 0:
        assert d(0, 1) == pytest.approx(1.0) and d(1, 5) == pytest.approx(1.0)
    # Proposition 2: d(1, 6) = (2p^2 + 3(1 - p)) / (p^2 + 1 - p) > 2 = d(1, 2) + d(2, 6).
    expected = (2 * p ** 2 + 3 * (1 - p)) / (p ** 2 + 1 - p)
    assert d(0, 5) == pytest.approx(expected, rel=1e-9)
    assert d(0, 5) > 2


# -- maze -----------------------------------------------------------------------------------
def test_maze_walls_block_and_noise_acts():
    env = tasks.make('maze2d_stochastic')
    maze = env.maze
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for action in rng.uniform(-1, 1, (400, 2)) * 3:  # out-of-range actions are clipped
        before = env.state_vector()
        state = env.step(action)[0][:2]
        assert not maze.blocked(*state)
        assert np.all(np.abs(state - before) <= 1.0 + 1e-9)
    # Pushing straight into a wall never crosses it: cell (5, 0) is wall, start beside it.
    quiet = tasks.make('maze2d_stochastic', noise_std=0.0)
    quiet.reset(seed=0)
    quiet.place_goal_point([4.5, 0.5, 0.0])
    for _ in range(5):
        x, y = quiet.step([1.0, 0.0])[0][:2]
        assert 4.9 <= x < 5.0 and y == 0.5
    # Noise is added to every action: the same action from the same place lands elsewhere.
    landings = set()
    for _ in range(5):
        env.place_goal_point([2.5, 2.5, 0.0])
        landings.add(tuple(env.step([0.5, 0.5])[0][:2].round(6)))
    assert len(landings) == 5
    quiet.place_goal_point([2.5, 2.5, 0.0])
    np.testing.assert_allclose(quiet.step([0.5, -0.25])[0][:2], [3.0, 2.25])


def test_bench_reports_ratios(capsys):
    from dnce_ros.bench.env import run_env_bench
    figures = run_env_bench(steps=60, task_names=['maze2d_stochastic', 'toy_chain'])
    assert set(figures['overhead_ratio']) == {'maze2d_stochastic', 'toy_chain'}
    assert list(figures)[0] == 'overhead_ratio'
    assert capsys.readouterr().out.strip().splitlines()[-1].startswith('{"overhead_ratio"')
