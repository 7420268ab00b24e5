"""`dnce demo --record`: offscreen GIFs with the goal drawn in, and what is refused up front."""
import numpy as np
import pytest
from PIL import Image

from dnce_ros.cli.main import main as dnce_main
from sim_bridge import recording, tasks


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
    recorder._draw_goal = lambda: None
    env.reset(seed=0)
    recorder.capture()
    recorder.close()
    assert np.abs(recorder.frames[0].astype(int) - recorder.frames[-1].astype(int)).sum() > 0


def test_frames_beyond_the_limit_are_counted_not_kept(tmp_path):
    env = tasks.make('fetch_reach')
    env.reset(seed=0)
    recorder = recording.GifRecorder(env, tmp_path / 'run.gif', size=(30, 40), max_frames=2)
    for _ in range(5):
        recorder.capture()
    assert (len(recorder.frames), recorder.dropped) == (2, 3)
    recorder.close()


@pytest.mark.parametrize('path, message', [
    ('run.png', 'name it \\*.gif'),
    ('missing/run.gif', 'does not exist'),
])
def test_unusable_record_paths_are_refused_by_name(tmp_path, path, message):
    with pytest.raises(recording.RecordingUnavailable, match=message):
        recording.check_record_path(tmp_path / path)


def test_a_task_without_a_scene_is_refused():
    with pytest.raises(recording.RecordingUnavailable, match='no MuJoCo scene'):
        recording.check_recordable(tasks.get_spec('maze2d_stochastic'))


def test_demo_without_a_checkpoint_stops_before_starting_anything(capsys):
    assert dnce_main(['demo', '--task', 'sawyer_bin', '--checkpoint',
                      '/nonexistent/ckpt.safetensors']) == 2
    assert 'does not exist' in capsys.readouterr().err


def test_demo_with_an_unwritable_record_path_stops_before_starting_anything(capsys):
    assert dnce_main(['demo', '--record', '/nonexistent/dir/run.gif']) == 2
    assert 'directory /nonexistent/dir does not exist' in capsys.readouterr().err
