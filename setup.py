"""ament_python package gevbev_ros (repo root): gevbev_core, gevbev_ros and the executables."""

from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "gevbev_ros"
# Executables as `ros2 run gevbev_ros <exe>` finds them: <prefix>/lib/gevbev_ros/<exe>.
# colcon installs the console scripts there (setup.cfg); pip ignores setup.cfg's script dir,
# so the same executables are also shipped as data files (scripts/, executable bit kept).
EXECUTABLES = {
    "cav_node": "gevbev_ros.nodes.cav_node:main",
    "ego_node": "gevbev_ros.nodes.ego_node:main",
    "gt_monitor": "gevbev_ros.nodes.gt_monitor:main",
    "cpm_meter": "gevbev_ros.nodes.cpm_meter:main",
    "bag_play": "gevbev_ros.nodes.bag_play:main",
}
exe_files = [f"scripts/{name}" for name in EXECUTABLES if Path("scripts", name).exists()]

DATA_FILES = [
    ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
    (f"share/{PACKAGE}", ["package.xml"]),
    (f"share/{PACKAGE}/config", [str(p) for p in sorted(Path("config").glob("*"))]),
    (f"share/{PACKAGE}/launch", [str(p) for p in sorted(Path("launch").glob("*.py"))]),
    # the embedded sample bag, so an installed demo or launch finds it by the package's share
    (f"share/{PACKAGE}/bags/sample", [str(p) for p in sorted(Path("bags/sample").glob("*"))]),
    (f"lib/{PACKAGE}", exe_files),
]

if __name__ == "__main__":  # tools/link_data_files.py reads DATA_FILES without building
    setup(
        name=PACKAGE,
        version="0.1.0",
        packages=find_packages(
            include=["gevbev_core", "gevbev_core.*", "gevbev_ros", "gevbev_ros.*"]
        ),
        package_data={"gevbev_core": ["weights/*.pt"]},
        data_files=DATA_FILES,
        install_requires=["numpy", "pyyaml"],
        zip_safe=True,
        maintainer="gevbev engineers",
        maintainer_email="eng@gevbev.dev",
        description="GevBEV cooperative perception: evidential BEV maps, uncertainty-based CPMs.",
        license="Apache-2.0",
        entry_points={
            "console_scripts": [f"{name} = {target}" for name, target in EXECUTABLES.items()]
            + ["gevbev = gevbev_ros.cli:main"],
        },
    )
