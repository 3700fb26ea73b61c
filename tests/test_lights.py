"""UsdLux -> radiometric quantities (docs/lights.md), checked numerically and through the loader.

The radiometric identities are checked against direct numerical integration (midpoint rule,
relative tolerance 1e-6), not against the same formula written twice.
"""
from __future__ import annotations

import numpy as np
import pytest

from gipipe.scene.lights import LightInputs, blackbody_rgb, radiometric, scaled_emission
from gipipe.scene import load_stage


def integrate_cap_irradiance(radiance: float, half_angle: float, n: int = 200_000) -> float:
    """E = integral over a cone of half-angle a around the normal of L cos(theta) d omega."""
    theta = (np.arange(n) + 0.5) / n * half_angle
    return float(np.sum(radiance * np.cos(theta) * np.sin(theta)) * (half_angle / n) * 2 * np.pi)


def integrate_lambertian_exitance(radiance: float, n: int = 2000) -> float:
    """M = integral over the hemisphere of L cos(theta) d omega (should be pi L)."""
    theta = (np.arange(n) + 0.5) / n * (np.pi / 2)
    return float(np.sum(radiance * np.cos(theta) * np.sin(theta)) * (np.pi / 2 / n) * 2 * np.pi)


def test_scaled_emission_is_intensity_times_two_to_the_exposure_times_colour():
    s = scaled_emission(LightInputs(intensity=3.0, exposure=2.0, color=(1.0, 0.5, 0.25)))
    np.testing.assert_allclose(s, [12.0, 6.0, 3.0])


def test_colour_temperature_is_white_at_6500k_and_warm_below():
    np.testing.assert_allclose(blackbody_rgb(6500.0), [1, 1, 1], atol=1e-12)
    warm = blackbody_rgb(3000.0)
    assert warm[0] > warm[1] > warm[2]
    s = scaled_emission(LightInputs(enable_color_temperature=True, color_temperature=3000.0))
    np.testing.assert_allclose(s, warm)


@pytest.mark.parametrize("angle_deg", [0.53, 5.0, 30.0])
def test_distant_light_irradiance_is_the_integral_over_its_disc(angle_deg):
    inputs = LightInputs(intensity=2.0)
    e = radiometric("distant", inputs, angle_deg=angle_deg)["irradiance"]
    expected = integrate_cap_irradiance(2.0, np.radians(angle_deg) / 2)
    np.testing.assert_allclose(e, expected, rtol=1e-6)


def test_normalized_or_zero_angle_distant_light_gives_intensity_as_irradiance():
    for inputs, angle in ((LightInputs(intensity=5.0, normalize=True), 10.0),
                          (LightInputs(intensity=5.0), 0.0)):
        np.testing.assert_allclose(radiometric("distant", inputs, angle_deg=angle)["irradiance"],
                                   5.0)


@pytest.mark.parametrize("kind", ["sphere", "rect", "disk"])
def test_area_light_radiance_and_power(kind):
    area = 0.37
    plain = radiometric(kind, LightInputs(intensity=4.0), area=area)["radiance"]
    np.testing.assert_allclose(plain, 4.0)
    normalized = radiometric(kind, LightInputs(intensity=4.0, normalize=True), area=area)
    np.testing.assert_allclose(normalized["radiance"], 4.0 / area)
    # Power of a Lambertian emitter: exitance (integrated numerically) times area.
    power = integrate_lambertian_exitance(normalized["radiance"][0]) * area
    assert power == pytest.approx(np.pi * 4.0, rel=1e-6)      # independent of the size


def test_point_light_matches_the_far_field_of_its_sphere():
    r, s = 0.2, 3.0
    sphere_radiance = radiometric("sphere", LightInputs(intensity=s), area=4 * np.pi * r**2)
    point = radiometric("point", LightInputs(intensity=s), radius=r)["intensity"]
    # A Lambertian sphere seen from afar: I = L * projected area (pi r^2).
    np.testing.assert_allclose(point, sphere_radiance["radiance"] * np.pi * r**2)
    normalized = radiometric("point", LightInputs(intensity=s, normalize=True), radius=r)
    np.testing.assert_allclose(normalized["intensity"],
                               (s / (4 * np.pi * r**2)) * np.pi * r**2)   # = s / 4


def test_dome_radiance_is_the_scaled_emission():
    np.testing.assert_allclose(radiometric("dome", LightInputs(intensity=0.5,
                                                               exposure=1))["radiance"], 1.0)


def test_unknown_light_type_is_refused():
    with pytest.raises(ValueError, match="unknown light type"):
        radiometric("laser", LightInputs())


LIGHTS = """
def Mesh "Floor"
{
    int[] faceVertexCounts = [4]
    int[] faceVertexIndices = [0, 1, 2, 3]
    point3f[] points = [(-5, 0, 5), (5, 0, 5), (5, 0, -5), (-5, 0, -5)]
    uniform token subdivisionScheme = "none"
}
def DistantLight "Sun"
{
    float inputs:intensity = 3
    float inputs:angle = 2
    float3 xformOp:rotateXYZ = (-90, 0, 0)
    uniform token[] xformOpOrder = ["xformOp:rotateXYZ"]
}
def SphereLight "Bulb"
{
    float inputs:intensity = 10
    float inputs:radius = 0.25
    bool inputs:normalize = 1
    double3 xformOp:translate = (1, 2, 3)
    float3 xformOp:scale = (2, 2, 2)
    uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:scale"]
}
def SphereLight "Point"
{
    float inputs:intensity = 8
    float inputs:radius = 0.5
    bool treatAsPoint = 1
}
def RectLight "Panel"
{
    float inputs:intensity = 2
    float inputs:exposure = 1
    color3f inputs:color = (1, 0.5, 0.25)
    float inputs:width = 2
    float inputs:height = 1
    float3 xformOp:scale = (3, 2, 1)
    uniform token[] xformOpOrder = ["xformOp:scale"]
}
def DiskLight "Disk"
{
    float inputs:intensity = 6
    float inputs:radius = 0.5
    bool inputs:normalize = 1
}
def DomeLight "Sky"
{
    float inputs:intensity = 0.7
}
def CylinderLight "Tube"
{
}
"""


def test_every_usdlux_type_through_the_loader(usda):
    scene = load_stage(usda(LIGHTS))
    lights = {l.path.rsplit("/", 1)[1]: l for l in scene.lights}
    sun = lights["Sun"]
    assert sun.type == "distant" and sun.angle_deg == 2.0
    np.testing.assert_allclose(sun.normal, (0, -1, 0), atol=1e-7)   # local -Z, rotated down
    np.testing.assert_allclose(sun.irradiance, integrate_cap_irradiance(3, np.radians(1.0)),
                               rtol=1e-6)
    bulb = lights["Bulb"]
    assert bulb.type == "sphere" and bulb.radius == pytest.approx(0.5)   # scaled by 2
    np.testing.assert_allclose(bulb.position, (1, 2, 3))
    np.testing.assert_allclose(bulb.radiance, 10 / (4 * np.pi * 0.25))
    np.testing.assert_allclose(bulb.power(), np.pi * 10)               # normalize: power = pi s
    point = lights["Point"]
    assert point.type == "point"
    np.testing.assert_allclose(point.intensity, 8 * np.pi * 0.25)
    panel = lights["Panel"]
    assert panel.type == "rect" and panel.area == pytest.approx(2 * 1 * 3 * 2)
    np.testing.assert_allclose(panel.radiance, (4, 2, 1))
    np.testing.assert_allclose(panel.normal, (0, 0, -1))
    np.testing.assert_allclose(panel.axis_u, (3, 0, 0))
    np.testing.assert_allclose(panel.axis_v, (0, 1, 0))
    disk = lights["Disk"]
    assert disk.type == "disk" and disk.area == pytest.approx(np.pi * 0.25)
    np.testing.assert_allclose(disk.radiance, 6 / (np.pi * 0.25))
    np.testing.assert_allclose(lights["Sky"].radiance, 0.7, rtol=1e-6)
    assert "Tube" not in lights
    assert any("CylinderLight not supported" in w for w in scene.warnings)


@pytest.mark.parametrize("angle", [180.0, 270.0, 360.0])
def test_distant_light_wider_than_the_hemisphere_is_read_as_the_hemisphere(usda, angle):
    """An angle above 180 degrees has no disc to integrate over (sin^2(angle / 2) falls back to
    0 at 360): it is read as 180, E = pi s, with a warning naming the prim."""
    scene = load_stage(usda(f"""
def Mesh "Floor"
{{
    int[] faceVertexCounts = [4]
    int[] faceVertexIndices = [0, 1, 2, 3]
    point3f[] points = [(-5, 0, 5), (5, 0, 5), (5, 0, -5), (-5, 0, -5)]
}}
def DistantLight "Sun"
{{
    float inputs:intensity = 3
    float inputs:angle = {angle}
}}
"""))
    (light,) = scene.lights
    assert light.angle_deg == 180.0
    np.testing.assert_allclose(light.irradiance, 3 * np.pi, rtol=1e-12)
    warned = [w for w in scene.warnings if "/Sun" in w and "angle" in w]
    assert warned if angle > 180 else not warned


def test_mesh_light_api_makes_an_emissive_mesh(usda):
    scene = load_stage(usda("""
    def Mesh "Glow" (prepend apiSchemas = ["MeshLightAPI"])
    {
        int[] faceVertexCounts = [4]
        int[] faceVertexIndices = [0, 1, 2, 3]
        point3f[] points = [(0, 0, 0), (2, 0, 0), (2, 2, 0), (0, 2, 0)]
        uniform token subdivisionScheme = "none"
        float inputs:intensity = 8
        bool inputs:normalize = 1
    }
    """))
    (light,) = scene.lights
    assert light.type == "mesh" and light.mesh_index == 0
    np.testing.assert_allclose(light.radiance, 8 / 4.0)      # normalised by its 4 unit^2 area
    assert "emission" in scene.effects and "direct" in scene.effects


def test_info_reports_power_or_radiance_per_light(usda):
    from gipipe.cli.info import stage_info

    info = stage_info(load_stage(usda(LIGHTS)))
    by_type = {l["type"]: l for l in info["lights"]}
    assert set(by_type) == {"distant", "sphere", "point", "rect", "disk", "dome"}
    assert "irradiance" in by_type["distant"] and "radiance" in by_type["dome"]
    assert by_type["sphere"]["power"] == pytest.approx([np.pi * 10] * 3)
