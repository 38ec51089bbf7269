"""The renderer's pipeline: pybullet's EGL pass without its shadow map, for every client."""

from __future__ import annotations

import pkgutil

import pybullet as pb
import pytest
from pybullet_utils import bullet_client

from services.simulator.render import _elf_symbol, egl_shadow_map_off, load_egl


def test_egl_shadow_map_is_off_for_every_client_even_after_the_plugin_reloads() -> None:
    """Each client's EGL plugin draws no shadow map, also after an earlier client unloaded it."""
    loader = pkgutil.get_loader("eglRenderer")
    if loader is None:
        pytest.skip("pybullet's eglRenderer plugin is not installed")
    path = loader.get_filename()
    sym = _elf_symbol(path, "useShadowMap")
    assert sym is not None and sym[1] == 1  # the one-byte switch the workaround writes
    for _ in range(2):
        c = bullet_client.BulletClient(connection_mode=pb.DIRECT)
        try:
            assert load_egl(c)
            # Once switched off, switching again finds the flag and leaves it off.
            assert egl_shadow_map_off(path)
            _, _, rgba, _, _ = c.getCameraImage(
                32, 32, renderer=pb.ER_BULLET_HARDWARE_OPENGL, flags=pb.ER_NO_SEGMENTATION_MASK
            )
            assert rgba.shape == (32, 32, 4)
        finally:
            c.disconnect()
