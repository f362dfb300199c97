"""Surface materials of the simulated scenes, as a ToF sensor at 940 nm sees them.

`reflectivity` is the fraction of the 940 nm VCSEL light a surface returns towards the sensor at
normal incidence (the quantity ST quotes for its targets). Diffuse surfaces return
reflectivity * cos(incidence); specular ones (glass, mirrors) return light only when the sensor looks
at them within `ToFConfig.specular_cone_deg` of the surface normal, and `reflectivity` is then their
near-normal (retro) reflectance.

Values are approximate near-infrared reflectances. The two calibrated ones are ST's reference
targets for the VL53L5CX (DS13754, "white target 88 %", "grey target 17 %"); the others are typical
values for the material class at 0.9-1.0 um, chosen from the NASA JPL ECOSTRESS spectral library
(man-made materials) and Fresnel optics, as noted per entry. They set how far each surface is seen
(detection range scales with sqrt(reflectivity): 3.5 m * sqrt(R / 0.88)).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Material:
    """A surface material.

    name: key in MATERIALS. reflectivity: 0..1, at 940 nm, normal incidence. specular: True for
    mirror-like surfaces that return only near normal incidence. rgba: display colour, each 0..1.
    """

    name: str
    reflectivity: float
    specular: bool
    rgba: tuple[float, float, float, float]

    def __post_init__(self) -> None:
        if not 0.0 <= self.reflectivity <= 1.0:
            raise ValueError(f"Material {self.name!r}: reflectivity={self.reflectivity} must be in [0, 1]")
        if len(self.rgba) != 4 or not all(0.0 <= c <= 1.0 for c in self.rgba):
            raise ValueError(f"Material {self.name!r}: rgba={self.rgba} must be 4 values in [0, 1]")


_PALETTE = (
    # ST DS13754 reference white target: 88 % at 940 nm (the 3.5-4 m range figure is quoted for it).
    Material("white_paint", 0.88, False, (0.95, 0.95, 0.93, 1.0)),
    # ST DS13754 reference grey target: 17 % at 940 nm.
    Material("grey", 0.17, False, (0.45, 0.45, 0.47, 1.0)),
    # Unfinished / light lacquered wood (desk tops, doors): ~0.5 in the NIR (ECOSTRESS wood samples
    # rise from ~0.3 in the visible to 0.5-0.6 at 0.9-1.0 um); 0.5.
    Material("wood", 0.50, False, (0.62, 0.45, 0.28, 1.0)),
    # Grey cast concrete (pillars, corridor floor): ECOSTRESS construction concrete ~0.3-0.4 at 0.94 um.
    Material("concrete", 0.35, False, (0.62, 0.62, 0.60, 1.0)),
    # Vinyl / linoleum office floor, mid-tone: ~0.3 (between the grey target and concrete).
    Material("floor", 0.30, False, (0.55, 0.50, 0.45, 1.0)),
    # Office carpet tiles, dark: ~0.15 (dyed synthetic fibres, near the grey target).
    Material("carpet", 0.15, False, (0.30, 0.32, 0.38, 1.0)),
    # Upholstery / partition fabric: ~0.3 (textiles are bright in the NIR unless carbon-dyed).
    Material("fabric", 0.30, False, (0.30, 0.40, 0.55, 1.0)),
    # White mineral-fibre ceiling tiles: ~0.8 (matte white, slightly below white paint).
    Material("ceiling_tile", 0.80, False, (0.92, 0.92, 0.90, 1.0)),
    # Glazed white ceramic tile: bright diffuse body (~0.75) under a glossy glaze. The glaze adds a
    # mirror lobe, but the diffuse body still returns at all angles, so it is modelled diffuse.
    Material("tile", 0.75, False, (0.88, 0.90, 0.92, 1.0)),
    # Powder-coated / brushed steel (cabinets, fridge): ~0.55, rough enough to be diffuse.
    Material("steel", 0.55, False, (0.70, 0.72, 0.75, 1.0)),
    # Whiteboard: white enamel, ~0.8 diffuse.
    Material("whiteboard", 0.80, False, (0.98, 0.98, 0.98, 1.0)),
    # Float glass: Fresnel reflectance ~4 % per face at n = 1.5, two faces -> ~0.08, specular only;
    # the rest is transmitted (not modelled: a glass pane reads as no target off-normal).
    Material("glass", 0.08, True, (0.70, 0.85, 0.90, 0.35)),
    # Silvered / aluminised mirror: ~0.9 at 940 nm, specular only.
    Material("mirror", 0.90, True, (0.80, 0.85, 0.90, 1.0)),
    # Black felt / matte black paint: ~0.02, below the detection threshold at any range >~ 0.5 m.
    Material("black", 0.02, False, (0.05, 0.05, 0.05, 1.0)),
)

MATERIALS: dict[str, Material] = {m.name: m for m in _PALETTE}
"""Every material a scene may use, by name."""


def get_material(name: str) -> Material:
    """The Material called `name`; ValueError naming the known ones otherwise."""
    try:
        return MATERIALS[name]
    except KeyError:
        raise ValueError(f"unknown material {name!r}; expected one of {sorted(MATERIALS)}") from None
