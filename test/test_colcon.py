"""`colcon build` of the package in a fresh workspace puts everything where ROS 2 looks."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE_PARTS = ('package.xml', 'setup.py', 'setup.cfg', 'resource', 'dnce_ros', 'sim_bridge',
                 'training', 'config')


def test_colcon_build_installs_executables_found_by_ament_index(tmp_path):
    src = tmp_path / 'ws' / 'src' / 'dnce_ros'
    src.mkdir(parents=True)
    for part in PACKAGE_PARTS:
        source = ROOT / part
        if source.is_dir():
            shutil.copytree(source, src / part, ignore=shutil.ignore_patterns('__pycache__'))
        else:
            shutil.copy2(source, src / part)
    bin_dir = Path(sys.executable).parent
    env = dict(os.environ, PATH=f'{bin_dir}{os.pathsep}{os.environ["PATH"]}')
    build = subprocess.run([str(bin_dir / 'colcon'), 'build', '--base-paths', 'src',
                            '--event-handlers', 'console_cohesion+'],
                           cwd=tmp_path / 'ws', env=env, capture_output=True, text=True,
                           timeout=600)
    assert build.returncode == 0, build.stdout[-3000:] + build.stderr[-3000:]

    prefix = tmp_path / 'ws' / 'install' / 'dnce_ros'
    query = (
        'import os\n'
        'from ament_index_python.packages import get_package_prefix, '
        'get_package_share_directory\n'
        "prefix = get_package_prefix('dnce_ros')\n"
        "share = get_package_share_directory('dnce_ros')\n"
        "for exe in ('sim_bridge', 'policy_node', 'learner_node', 'dnce'):\n"
        "    path = os.path.join(prefix, 'lib', 'dnce_ros', exe)\n"
        "    assert os.access(path, os.X_OK), path\n"
        "assert os.path.isfile(os.path.join(share, 'package.xml'))\n"
        "print(sorted(os.listdir(os.path.join(share, 'config'))))\n"
    )
    env['AMENT_PREFIX_PATH'] = str(prefix)
    found = subprocess.run([sys.executable, '-c', query], env=env, capture_output=True,
                           text=True, timeout=60)
    assert found.returncode == 0, found.stderr
    configs = eval(found.stdout.strip())  # a printed list of file names
    assert {'dnce.yaml', 'policy_node.yaml', 'sim_bridge.yaml'} <= set(configs)
