import os

os.environ.setdefault("MUJOCO_GL", "egl")
# Tests run on two cores: keep torch from oversubscribing them.
os.environ.setdefault("OMP_NUM_THREADS", "2")
