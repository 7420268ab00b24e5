"""`dnce demo --record`: offscreen GIFs with the goal drawn in, and what is refused up front."""
import dataclasses
import re
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from dnce_ros.cli.main import main as dnce_main
from dnce_ros.orchestration.processes import ros_environment
from sim_bridge import recording, tasks, topdown


def test_a_recording_holds_every_captured_frame_with_the_goal_drawn(tmp_path):
    env = tasks.make('fetch_reach')
    env.reset(seed=0)
    recorder = recording.GifRecorder(env, tmp_path / 'run.gif', size=(60, 80))
    recorder.capture()
    for _ in range(3):
        env.step(np.zeros(4))
        recorder.capture()
    recorder.flush()
    gif = Image.open(tmp_path / 'run.gif')
    assert (gif.size, gif.n_frames) == ((80, 60), 4)
    assert not (tmp_path / 'run.gif.tmp').exists()
    # The same state rendered without the goal differs from the recorded frame.
    recorder.scene.draw_goal = lambda: None
    env.reset(seed=0)
    recorder.capture()
    recorder.close()
    assert np.abs(recorder.frames[0].astype(int) - recorder.frames[-1].astype(int)).sum() > 0


@pytest.mark.parametrize('task', ['fetch_reach', 'maze2d_stochastic', 'toy_chain'])
def test_frames_beyond_the_limit_are_counted_not_kept(tmp_path, task):
    env = tasks.make(task)
    env.reset(seed=0)
    recorder = recording.GifRecorder(env, tmp_path / 'run.gif', size=(30, 40), max_frames=2)
    for _ in range(5):
        recorder.capture()
        env.step(env.action_space.sample())  # distinct frames: the GIF merges equal ones
    assert (len(recorder.frames), recorder.dropped) == (2, 3)
    # A random maze step can bump a wall and leave a 30 x 40 frame unchanged, and the GIF
    # writer merges equal frames.
    distinct = 1 + int(not np.array_equal(*recorder.frames))
    recorder.close()
    gif = Image.open(tmp_path / 'run.gif')
    assert (gif.size, gif.n_frames) == ((40, 30), distinct)
    assert not (tmp_path / 'run.gif.tmp').exists()


@pytest.mark.parametrize('path, message', [
    ('run.png', 'name it \\*.gif'),
    ('missing/run.gif', 'does not exist'),
])
def test_unusable_record_paths_are_refused_by_name(tmp_path, path, message):
    with pytest.raises(recording.RecordingUnavailable, match=message):
        recording.check_record_path(tmp_path / path)


def test_every_registered_task_has_a_renderer():
    for task in tasks.TASKS:
        recording.check_recordable(tasks.get_spec(task))
    assert recording.scene_class(tasks.get_spec('fetch_push_image')) is recording.MujocoScene
    assert recording.scene_class(tasks.get_spec('maze2d_stochastic')) is topdown.MazeScene
    assert recording.scene_class(tasks.get_spec('toy_trap')) is topdown.GraphScene


def test_a_task_without_a_renderer_is_refused_by_name():
    # A user's own task, and an image variant of it: nothing knows how to draw either.
    own = dataclasses.replace(tasks.get_spec('maze2d_stochastic'), name='my_maze')
    image = dataclasses.replace(tasks.get_spec('fetch_reach_image'), name='my_maze_image',
                                vector_task='my_maze')
    for spec in (own, image):
        with pytest.raises(recording.RecordingUnavailable,
                           match=f'^{spec.name} has no renderer .*maze2d_stochastic'):
            recording.check_recordable(spec)


def maze_frame(size, position, goal):
    env = tasks.make('maze2d_stochastic')
    env.reset(seed=0)
    env.maze.position = np.array(position, dtype=np.float64)
    env.set_goal_position([*goal, 0.0])
    scene = topdown.MazeScene(env, env.spec_, size or topdown.MazeScene.preferred_size(env.spec_))
    return env, scene, scene.render()


@pytest.mark.parametrize('size', [None, (60, 80)])
def test_a_maze_frame_has_the_walls_where_the_maze_has_them_and_the_goal_disc(size):
    agent, goal = (0.5, 0.5), (9.5, 9.5)
    env, scene, frame = maze_frame(size, agent, goal)

    def colour(x, y):
        col, row = scene.pixel(x, y)
        return tuple(frame[int(row), int(col)])

    walls = env.maze.walls
    checked = 0
    for row, col in np.ndindex(walls.shape):
        centre = (col + 0.5, row + 0.5)
        if min(np.hypot(*np.subtract(centre, agent)), np.hypot(*np.subtract(centre, goal))) < 1.5:
            continue  # the agent, its trail and the goal disc are drawn over these cells
        assert colour(*centre) == (topdown.WALL if walls[row, col] else topdown.FLOOR), (row, col)
        checked += 1
    assert checked > 100 and walls.sum() > 10
    assert colour(*goal) == topdown.GREEN  # the goal dot
    inside = np.array(colour(goal[0] + 0.8, goal[1]), dtype=int)  # floor under the disc
    blend = (1 - topdown.GOAL_ALPHA) * np.array(topdown.FLOOR) + topdown.GOAL_ALPHA * np.array(
        topdown.GREEN)
    assert np.abs(inside - blend).max() <= 1
    assert colour(goal[0], goal[1] + 1.3) == topdown.FLOOR  # beyond the success radius
    assert colour(*agent) == topdown.AGENT


def test_the_maze_trail_starts_afresh_each_episode():
    env, scene, _ = maze_frame(None, (0.5, 0.5), (9.5, 9.5))
    for _ in range(4):
        env.step(np.array([1.0, 1.0]))
        scene.render()
    assert len(scene.trail) == 5
    env.reset(seed=1)
    scene.render()
    assert scene.trail == [tuple(env.maze.position)]


def test_a_toy_frame_highlights_the_current_state_and_rings_the_goal():
    env = tasks.make('toy_trap')
    env.reset(seed=0)
    scene = topdown.GraphScene(env, env.spec_, topdown.GraphScene.preferred_size(env.spec_))

    def fills(frame):  # a pixel inside each state's circle, below its label
        return [tuple(frame[int(y + 0.7 * scene.radius), int(x)]) for x, y in scene.node_px]

    def rings(frame):  # a pixel of the green ring's band, below each state (no edge there)
        ring = scene.radius + max(2.0, scene.radius * 0.3)
        return [tuple(frame[int(y + ring - 1), int(x)]) for x, y in scene.node_px]

    first = scene.render()
    assert fills(first) == [topdown.AGENT] + [topdown.PAGE] * 3  # s1, the start
    assert rings(first) == [topdown.PAGE] * 3 + [topdown.GREEN]  # s4, the goal
    env.step(1)  # a2: surely to s2
    second = scene.render()
    assert fills(second) == [topdown.PAGE, topdown.AGENT, topdown.PAGE, topdown.PAGE]
    # The transition just taken (s1 -> s2) is drawn in its own colour.
    (x0, y0), (x1, y1) = scene.node_px[0], scene.node_px[1]
    assert tuple(second[int((y0 + y1) / 2), int((x0 + x1) / 2)]) == topdown.TAKEN
    assert tuple(first[int((y0 + y1) / 2), int((x0 + x1) / 2)]) == topdown.FAINT
    assert scene.edges[0, 3] == 'a1: 0.1' and scene.edges[1, 3] == '1'


@pytest.mark.dds
def test_a_maze_demo_through_ros_records_one_frame_per_goal_and_step(tmp_path):
    gif = tmp_path / 'maze.gif'
    proc = subprocess.run([sys.executable, '-m', 'dnce_ros.cli.main', 'demo', '--task',
                           'maze2d_stochastic', '--goals', '2', '--record', str(gif)],
                          env=ros_environment(), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    # The report's table: one row per goal, its steps in the sixth column.
    steps = [int(m.group(1)) for m in re.finditer(
        r'^\s+\d+\s+[-\d.]+\s+[-\d.]+\s+[-\d.]+\s+\w+\s+(\d+)\s', proc.stdout, re.M)]
    assert len(steps) == 2, proc.stdout
    frames = Image.open(gif)
    assert frames.size == topdown.MazeScene.preferred_size(tasks.get_spec(
        'maze2d_stochastic'))[::-1]
    # The frame as each goal arrives, then one per step (none of a goal-less reset).
    assert frames.n_frames == 2 + sum(steps) > 1


def test_demo_without_a_checkpoint_stops_before_starting_anything(capsys):
    assert dnce_main(['demo', '--task', 'sawyer_bin', '--checkpoint',
                      '/nonexistent/ckpt.safetensors']) == 2
    assert 'does not exist' in capsys.readouterr().err


def test_demo_of_a_task_that_ships_no_checkpoint_names_the_command_that_trains_one(capsys):
    assert dnce_main(['demo', '--task', 'fetch_reach_image']) == 2  # image tasks ship none
    err = capsys.readouterr().err
    assert 'no checkpoint ships for task fetch_reach_image' in err
    assert 'dnce train --task fetch_reach_image' in err


def test_demo_with_an_unwritable_record_path_stops_before_starting_anything(capsys):
    assert dnce_main(['demo', '--record', '/nonexistent/dir/run.gif']) == 2
    assert 'directory /nonexistent/dir does not exist' in capsys.readouterr().err


def test_a_demo_that_timed_no_action_reports_no_latency_instead_of_failing(capsys):
    from dnce_ros.orchestration.demo import print_report, summarize
    onset = {'goal': [0.0, 0.7, 0.05], 'success': True, 'steps': 1, 'reason': 'success',
             'final_distance': 0.046}
    report = summarize('sawyer_bin', 1, [onset], [], {'policy_node': 0, 'sim_bridge': 0})
    assert (report['success_rate'], report['mean_steps_to_goal'], report['actions']) == (
        1.0, 1.0, 0)
    assert report['latency_p50_us'] is None and report['latency_p99_us'] is None
    print_report(report)
    assert 'no action timed' in capsys.readouterr().out
    timed = summarize('sawyer_bin', 1, [onset], [1000, 3000], {})
    assert (timed['latency_p50_us'], timed['actions']) == (2.0, 2)


@pytest.mark.dds
def test_a_demo_whose_goal_is_met_at_onset_exits_cleanly():
    # sawyer_bin's goal for demo seed 17 lies within the success radius of the block as the
    # sim resets it, so the episode ends at the first observation, usually before any action.
    proc = subprocess.run([sys.executable, '-m', 'dnce_ros.cli.main', 'demo', '--task',
                           'sawyer_bin', '--goals', '1', '--seed', '17'],
                          env=ros_environment(), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert 'success rate 1.00 over 1 goals' in proc.stdout
