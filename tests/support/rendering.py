"""Procedural scenes rendered once and shared by the tests that need the same one."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from orbit.space import ExplorationSpace
    from scenes.scene import RenderedOrbit
    from scenes.world import SceneConfig


class Rendered:
    """Procedural scenes rendered once per session; tests must not modify what they get."""

    def __init__(self) -> None:
        self._orbits: dict[tuple[SceneConfig, int], RenderedOrbit] = {}

    def orbit(self, config: SceneConfig, seed: int) -> RenderedOrbit:
        """``scenes.scene.render_orbit(config, seed)``, rendered on first use."""
        from scenes.scene import render_orbit

        key = (config, seed)
        if key not in self._orbits:
            self._orbits[key] = render_orbit(config, seed)
        return self._orbits[key]

    def space(self, config: SceneConfig, seed: int) -> ExplorationSpace:
        """``scenes.scene.render_space(config, seed)``, rendered on first use."""
        return self.orbit(config, seed).space
