"""Lay out setup.py's data files in a prefix as symlinks (the editable twin of `pip install .`).

An editable install skips data_files, yet `ros2 run` and ament_index need them in the prefix:
share/ament_index/.../gevbev_ros, share/gevbev_ros/package.xml and lib/gevbev_ros/<exe>.
Usage: python tools/link_data_files.py PREFIX
"""

import runpy
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    prefix = Path(sys.argv[1]).resolve()
    setup_vars = runpy.run_path(str(ROOT / "setup.py"), run_name="gevbev_setup")
    package = setup_vars["PACKAGE"]
    for sub in (f"lib/{package}", f"share/{package}"):
        stale = prefix / sub
        for link in stale.rglob("*") if stale.exists() else ():
            if link.is_symlink() and not link.exists():
                link.unlink()
    for target_dir, files in setup_vars["DATA_FILES"]:
        for name in files:
            source = ROOT / name
            dest = prefix / target_dir / source.name
            dest.parent.mkdir(parents=True, exist_ok=True)
            if dest.is_symlink() or dest.exists():
                dest.unlink()
            dest.symlink_to(source)


if __name__ == "__main__":
    main()
