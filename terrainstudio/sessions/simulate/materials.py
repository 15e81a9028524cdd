"""Terrain materials of the simulated worlds: how each one looks, returns lidar and bears a robot.

One table (:data:`MATERIALS`) holds every material of every world; a world's per-cell ``material``
layer stores indices into it, and the same index is the terrain *class* id written as truth
(``class_names = MATERIAL_NAMES``; 0 = ``unknown`` is never placed in a world).

Lidar behaviour per material (doc 000: flexible terrain and lidar-unfriendly surfaces):

* ``rigid`` surfaces return the true surface plus Gaussian range noise;
* ``canopy`` materials (grass, bushes) return from the top of the vegetation, which lies
  ``canopy_min .. canopy_max`` metres above the rigid support (doc 000 Table II, "partially
  flexible terrain"): the support stays lidar-immeasurable;
* ``absorbing`` materials (shallow water, black rubber / fabric) drop most returns (``dropout``)
  and the remaining ones carry large noise (``noise_m``).

Interaction per material (docs 001 / 003): ``cot`` is the dimensionless cost of transport on flat
ground (``CoT = P / (m g v)``), ``stiffness`` (0..1) shapes the ground-reaction force at touchdown
(hard ground: sharp impact peak; soft ground: damped), ``sinkage_m`` how far a foot sinks.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Material", "MATERIALS", "MATERIAL_NAMES", "material_id", "HOLD_CLASS_NAMES"]


@dataclass(frozen=True)
class Material:
    """One terrain material.

    Attributes:
        name: class name (the words of the field: ``grass``, ``asphalt``, ``shallow_water``...).
        lidar: ``"rigid"``, ``"canopy"`` or ``"absorbing"``.
        noise_m: standard deviation of the lidar range noise (metres).
        dropout: probability that a ray hitting this material gives no return.
        canopy_min, canopy_max: for ``canopy``: vegetation height above the support (metres).
        intensity: mean lidar return intensity (0..1).
        color: base RGB colour (0..255).
        texture: amplitude (0..1) of the procedural texture on the colour.
        cot: cost of transport on flat ground (dimensionless).
        stiffness: 0 (very soft) .. 1 (rigid) ground-reaction behaviour.
        sinkage_m: foot / track sinkage into the material (metres).
    """

    name: str
    lidar: str = "rigid"
    noise_m: float = 0.01
    dropout: float = 0.0
    canopy_min: float = 0.0
    canopy_max: float = 0.0
    intensity: float = 0.5
    color: tuple[int, int, int] = (128, 128, 128)
    texture: float = 0.1
    cot: float = 0.5
    stiffness: float = 1.0
    sinkage_m: float = 0.0


MATERIALS: tuple[Material, ...] = (
    Material("unknown"),
    Material("concrete", intensity=0.55, color=(170, 170, 165), texture=0.06, cot=0.45, stiffness=1.0),
    Material("wood", intensity=0.6, color=(176, 132, 84), texture=0.15, cot=0.5, stiffness=0.9),
    Material("metal", noise_m=0.015, intensity=0.8, color=(120, 125, 135), texture=0.05, cot=0.5, stiffness=1.0),
    Material("asphalt", intensity=0.25, color=(70, 70, 75), texture=0.12, cot=0.45, stiffness=1.0),
    Material("gravel", noise_m=0.012, intensity=0.45, color=(150, 120, 100), texture=0.35, cot=0.65, stiffness=0.75, sinkage_m=0.01),
    Material("grass", lidar="canopy", noise_m=0.02, canopy_min=0.1, canopy_max=0.5, intensity=0.4, color=(70, 140, 55), texture=0.3, cot=0.7, stiffness=0.6, sinkage_m=0.01),
    Material("bushes", lidar="canopy", noise_m=0.03, canopy_min=0.3, canopy_max=0.5, intensity=0.35, color=(40, 95, 35), texture=0.4, cot=0.95, stiffness=0.5, sinkage_m=0.02),
    Material("dirt", intensity=0.35, color=(110, 80, 55), texture=0.2, cot=0.75, stiffness=0.55, sinkage_m=0.015),
    Material("sand", intensity=0.6, color=(215, 190, 130), texture=0.1, cot=1.1, stiffness=0.3, sinkage_m=0.03),
    Material("shallow_water", lidar="absorbing", noise_m=0.15, dropout=0.9, intensity=0.05, color=(60, 90, 120), texture=0.08, cot=1.2, stiffness=0.4, sinkage_m=0.02),
    Material("black_surface", lidar="absorbing", noise_m=0.08, dropout=0.85, intensity=0.02, color=(18, 18, 20), texture=0.05, cot=0.9, stiffness=0.8),
    Material("rock", noise_m=0.01, intensity=0.5, color=(125, 118, 110), texture=0.25, cot=0.8, stiffness=1.0),
    Material("cobblestone", intensity=0.5, color=(140, 130, 120), texture=0.3, cot=0.6, stiffness=1.0),
    Material("wall", intensity=0.6, color=(215, 210, 200), texture=0.04, cot=0.5, stiffness=1.0),
    Material("hold", intensity=0.7, color=(230, 120, 40), texture=0.05, cot=0.5, stiffness=1.0),
    Material("ceiling", intensity=0.5, color=(200, 200, 200), texture=0.02, cot=0.5, stiffness=1.0),
)

MATERIAL_NAMES: list[str] = [m.name for m in MATERIALS]

#: Hold classes of doc 004 (the painting colours: foot = blue, hand = green, both = red).
HOLD_CLASS_NAMES: list[str] = ["none", "foot", "hand", "both"]


def material_id(name: str) -> int:
    """Index of a material in :data:`MATERIALS` (raises ``ValueError`` naming the known ones)."""
    try:
        return MATERIAL_NAMES.index(name)
    except ValueError:
        raise ValueError(f"material: expected one of {MATERIAL_NAMES}, found {name!r}") from None
