"""Where the tests find the data the project reads but never ships (`../shared/`, which CI has).

`MPNET_SIMPLE2D` holds MPNet's Simple2D layout files (`obs.dat`,
`obs_perm2.dat`); tests whose thresholds were set on MPNet's environments
run on them through `config.data.mpnet_layouts`. The environment variable
`MPNET_SIMPLE2D_DIR` overrides the folder.

`PANDA_MBM` holds the Franka Panda's sphere model and SRDF and
MotionBenchMaker's problems (`panda_spherized.urdf`, `panda.srdf`,
`problems.tar.bz2`; see its `README.md`). The environment variable
`PANDA_MBM_DIR` overrides the folder.
"""

import os

_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
MPNET_SIMPLE2D = os.environ.get(
  "MPNET_SIMPLE2D_DIR", os.path.join(_ROOT, "shared", "mpnet_simple2d")
)
PANDA_MBM = os.environ.get("PANDA_MBM_DIR", os.path.join(_ROOT, "shared", "panda_mbm"))
