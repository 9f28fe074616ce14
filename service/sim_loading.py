"""Loading the simulated world without a traceback when MuJoCo cannot run here.

MuJoCo checks MUJOCO_GL when it is first imported and needs an OpenGL library to render;
either can fail on a user's machine. Importing this module imports neither.
"""

from __future__ import annotations

import os

HEADLESS_HINT = "headless machines need MUJOCO_GL=egl and the Debian packages libegl1 and libgl1-mesa-dri"


class SimUnavailable(RuntimeError):
    """The simulated world cannot be loaded or cannot render on this machine (one line)."""


def load_sim():
    """The fidex.service.sim package (rendering headless through EGL unless MUJOCO_GL says otherwise),
    or SimUnavailable saying why MuJoCo would not load."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        import fidex.service.sim as sim
    except ModuleNotFoundError as err:
        raise SimUnavailable(f"the simulated world needs {err.name}, which is not installed: "
                             f"pip install 'fidex[sim]'") from None
    except (ImportError, OSError, RuntimeError) as err:
        raise SimUnavailable(f"cannot load MuJoCo ({' '.join(str(err).split())}); {HEADLESS_HINT}") from None
    return sim
