import os
import tempfile

import pytest

# textures and other caches go to a per-session temp dir unless the user set one
os.environ.setdefault("LVS_CACHE", os.path.join(tempfile.gettempdir(), "lvs-test-cache"))


@pytest.fixture(scope="session")
def textured_scene():
    from lvs.scenes import make_scene

    return make_scene("textured", 0)
