// raster_direct.frag.glsl: direct radiance from one light, added (ONE, ONE) into the direct
// target: L_o = albedo / pi * E_unshadowed * V, with E from raster_lights.glsl (exact for every
// area light, lighting.py module doc) and V the light's shadow-map visibility.
// Defines: none.

#include "common.glsl"
#include "raster_lights.glsl"

uniform sampler2D u_position;
uniform sampler2D u_normal;
uniform sampler2D u_albedo;
uniform sampler2D u_visibility;
uniform int u_use_visibility;

uniform int u_light_type;       // 0 distant, 1 point, 2 sphere, 3 rect, 4 disk, 5 mesh
uniform vec3 u_light_value;     // irradiance (distant), intensity (point) or radiance
uniform vec3 u_light_position;  // view space
uniform vec3 u_light_normal;    // view space: direction light travels (distant), emission axis
uniform vec3 u_light_u;         // rect: half width vector; disk: radius vectors
uniform vec3 u_light_v;
uniform float u_light_radius;
uniform int u_polygon_count;    // mesh light: polygons in the buffer below

// Emitting polygons of a mesh light, view space: 5 vec4 each (4 vertices, the 4th unused for a
// triangle, the first three's w the polygon's radiance relative to u_light_value per channel;
// then the front normal with the vertex count in w). Coplanar triangle pairs that form a convex
// quad of one radiance are merged on the CPU (Lambert's formula is additive over polygons).
layout(std430, binding = 0) readonly buffer EmitterTriangles { vec4 u_emitter[]; };

out vec4 out_radiance;

// E (not E / L) at p with normal n from the current light.
vec3 irradiance(vec3 p, vec3 n) {
    if (u_light_type == 0) return u_light_value * max(dot(n, -u_light_normal), 0.0);
    if (u_light_type == 1) {
        vec3 d = u_light_position - p;
        float d2 = dot(d, d);
        return u_light_value * max(dot(n, d), 0.0) * inversesqrt(d2) / d2;
    }
    if (u_light_type == 2)
        return u_light_value * gp_sphere_irradiance(u_light_position - p, u_light_radius, n);
    if (u_light_type == 3) {
        if (dot(u_light_normal, p - u_light_position) <= 0.0) return vec3(0.0);  // one-sided
        vec3 c = u_light_position - p;
        gp_polygon[0] = c + u_light_u + u_light_v;
        gp_polygon[1] = c - u_light_u + u_light_v;
        gp_polygon[2] = c - u_light_u - u_light_v;
        gp_polygon[3] = c + u_light_u - u_light_v;
        return u_light_value * gp_polygon_irradiance(4, n);
    }
    if (u_light_type == 4)
        return u_light_value * gp_disk_irradiance(u_light_position - p, u_light_normal,
                                                  u_light_u, u_light_v, n);
    vec3 e = vec3(0.0);
    for (int t = 0; t < u_polygon_count; ++t) {
        vec4 front = u_emitter[5 * t + 4];   // xyz: front normal, w: vertex count (3 or 4)
        vec3 a = u_emitter[5 * t].xyz;
        if (dot(front.xyz, p - a) <= 0.0) continue;   // behind a one-sided emitter
        int count = int(front.w);
        for (int i = 0; i < count; ++i) gp_polygon[i] = u_emitter[5 * t + i].xyz - p;
        // This polygon's radiance relative to u_light_value (a textured emitter's mean over it).
        vec3 relative = vec3(u_emitter[5 * t].w, u_emitter[5 * t + 1].w, u_emitter[5 * t + 2].w);
        e += relative * gp_polygon_irradiance(count, n);
    }
    return u_light_value * e;
}

void main() {
    ivec2 pixel = ivec2(gl_FragCoord.xy);
    vec4 position = texelFetch(u_position, pixel, 0);
    if (position.w == 0.0) { out_radiance = vec4(0.0); return; }
    vec3 n = texelFetch(u_normal, pixel, 0).xyz;
    vec3 albedo = texelFetch(u_albedo, pixel, 0).rgb;
    float visibility = 1.0;
    if (u_use_visibility != 0) {   // (sum w V, sum w), shadow_visibility.frag.glsl
        vec2 vw = texelFetch(u_visibility, pixel, 0).rg;
        visibility = vw.y > 0.0 ? vw.x / vw.y : 1.0;
    }
    vec3 e = irradiance(position.xyz, n);
    out_radiance = vec4(albedo * gp_INV_PI * e * clamp(visibility, 0.0, 1.0), 0.0);
}
