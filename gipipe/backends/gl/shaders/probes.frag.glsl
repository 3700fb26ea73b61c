// probes.frag.glsl: indirect (and, baked, direct) light from a grid of irradiance probes.
// Majercik, Guertin, Nowrouzezahrai, McGuire, "Dynamic Diffuse Global Illumination with
// Ray-Traced Irradiance Fields", JCGT 8(2), 2019 (DDGI), sec. 4.3 (the probe blend) and sec. 4.2
// (the Chebyshev visibility test on depth moments); the backface and crush weights are RTXGI's.
// Per pixel: the 8 probes of the grid cell around the biased point, each weighted by
//   trilinear x backface ((dot(dir to probe, n) + 1) / 2)^2 + 0.2 x [Chebyshev, u_visibility 1],
// the weights normalised; E(n) = sum_k c_k Y_k(n) of the blended probes (SH L2, irradiance
// coefficients, gipipe.lights' basis); radiance = albedo / pi * E(n) (a Lambertian receiver).
// Positions are camera-relative world units (p_world - eye), as the G-buffer's view space.
// Defines: none.

uniform sampler2D u_position;     // RGBA32F view-space position, w = 1 on geometry
uniform sampler2D u_normal;       // RGBA32F view-space shading normal (mapped), w = 1 on geometry
uniform sampler2D u_albedo;       // RGBA32F diffuse albedo
uniform sampler2D u_sh;           // RGBA32F probe i's 18 texels at (col * 18 + k, row):
                                  // k < 9 indirect, 9..17 direct coefficients (rgb)
uniform sampler2D u_moments;      // RGBA32F probe i's R x R octahedral tile: (mean, mean^2)
uniform mat3 u_world_from_view;   // rotation of the view frame
uniform vec3 u_first;             // probe (0, 0, 0), camera-relative world units
uniform vec3 u_cell;              // world units between neighbouring probes, per axis
uniform ivec3 u_counts;           // probes per axis
uniform int u_atlas_columns;      // probes per row of the textures' atlas
uniform int u_depth_resolution;   // R
uniform int u_visibility;         // 0: none, 1: Chebyshev (DDGI)
uniform float u_normal_bias;      // world units along the normal
uniform float u_view_bias;        // world units towards the viewer
uniform int u_orthographic;
uniform int u_with_direct;        // also write the probes' direct light

layout(location = 0) out vec4 out_indirect;
layout(location = 1) out vec4 out_direct;

const float PR_PI = 3.14159265358979;

ivec2 pr_atlas(int probe) {
    return ivec2(probe % u_atlas_columns, probe / u_atlas_columns);
}

// Octahedral encoding (Cigolle et al. 2014), [0, 1]^2; mirrors probes.octahedral_encode.
vec2 pr_oct_encode(vec3 d) {
    d /= abs(d.x) + abs(d.y) + abs(d.z);
    vec2 xy = d.xy;
    if (d.z < 0.0) {
        vec2 s = vec2(xy.x >= 0.0 ? 1.0 : -1.0, xy.y >= 0.0 ? 1.0 : -1.0);
        xy = (1.0 - abs(xy.yx)) * s;
    }
    return 0.5 * xy + 0.5;
}

// Bilinear (mean, mean^2) from the probe's tile, clamped to the tile.
vec2 pr_moments(int probe, vec3 d) {
    int r = u_depth_resolution;
    vec2 t = pr_oct_encode(d) * float(r) - 0.5;
    vec2 base = floor(t);
    vec2 f = t - base;
    ivec2 tile = pr_atlas(probe) * r;
    vec2 m = vec2(0.0);
    for (int k = 0; k < 4; ++k) {
        ivec2 o = ivec2(k & 1, k >> 1);
        ivec2 texel = clamp(ivec2(base) + o, ivec2(0), ivec2(r - 1));
        float w = (o.x == 1 ? f.x : 1.0 - f.x) * (o.y == 1 ? f.y : 1.0 - f.y);
        m += w * texelFetch(u_moments, tile + texel, 0).xy;
    }
    return m;
}

vec3 pr_irradiance(int probe, int first, vec3 n) {
    ivec2 at = pr_atlas(probe) * ivec2(18, 1) + ivec2(first, 0);
    vec3 c[9];
    for (int k = 0; k < 9; ++k) {
        c[k] = texelFetch(u_sh, at + ivec2(k, 0), 0).rgb;
    }
    // The real basis in the order of gipipe.scene.lights.sh9: 1, y, z, x, xy, yz, 3z^2 - 1,
    // xz, x^2 - y^2.
    return 0.282095 * c[0]
        + 0.488603 * (n.y * c[1] + n.z * c[2] + n.x * c[3])
        + 1.092548 * (n.x * n.y * c[4] + n.y * n.z * c[5] + n.x * n.z * c[7])
        + 0.315392 * (3.0 * n.z * n.z - 1.0) * c[6]
        + 0.546274 * (n.x * n.x - n.y * n.y) * c[8];
}

void main() {
    ivec2 pixel = ivec2(gl_FragCoord.xy);
    vec4 p_view = texelFetch(u_position, pixel, 0);
    vec4 n_view = texelFetch(u_normal, pixel, 0);
    vec3 albedo = texelFetch(u_albedo, pixel, 0).rgb;
    out_indirect = vec4(0.0);
    out_direct = vec4(0.0);
    if (n_view.w <= 0.0) {
        return;
    }
    vec3 p = u_world_from_view * p_view.xyz;
    vec3 n = normalize(u_world_from_view * n_view.xyz);
    vec3 to_eye = u_orthographic == 1 ? u_world_from_view * vec3(0.0, 0.0, 1.0)
                                      : normalize(-p);
    // DDGI's surface bias: off the surface along the normal and towards the viewer.
    vec3 biased = p + u_normal_bias * n + u_view_bias * to_eye;

    vec3 g = (biased - u_first) / u_cell;
    ivec3 last = u_counts - 1;
    ivec3 base = clamp(ivec3(floor(g)), ivec3(0), max(last - 1, ivec3(0)));
    vec3 alpha = clamp(g - vec3(base), 0.0, 1.0);
    alpha = mix(alpha, vec3(0.0), vec3(equal(last, ivec3(0))));

    vec3 indirect = vec3(0.0);
    vec3 direct = vec3(0.0);
    float total = 0.0;
    for (int corner = 0; corner < 8; ++corner) {
        ivec3 offset = ivec3(corner & 1, (corner >> 1) & 1, corner >> 2);
        ivec3 cell = min(base + offset, last);
        int probe = cell.x + u_counts.x * (cell.y + u_counts.y * cell.z);
        vec3 probe_p = u_first + vec3(cell) * u_cell;
        vec3 tri = mix(1.0 - alpha, alpha, vec3(offset));
        float weight = 1.0;
        // Smooth backface test (RTXGI): probes behind the surface count less.
        vec3 to_probe = normalize(probe_p - p);
        float facing = max(0.0001, (dot(to_probe, n) + 1.0) * 0.5);
        weight *= facing * facing + 0.2;
        if (u_visibility == 1) {
            // Chebyshev's one-sided inequality on the probe's depth moments (DDGI eq. 4).
            vec3 from_probe = biased - probe_p;
            float r = length(from_probe);
            vec2 m = pr_moments(probe, from_probe / max(r, 1e-30));
            if (r > m.x) {
                float variance = abs(m.x * m.x - m.y);
                float d = r - m.x;
                float chebyshev = variance / (variance + d * d);
                weight *= max(chebyshev * chebyshev * chebyshev, 0.0);
            }
        }
        weight = max(0.000001, weight);
        // Crush tiny weights (RTXGI): a probe seen at 20 % visibility or less fades out fast.
        const float crush = 0.2;
        if (weight < crush) {
            weight *= weight * weight / (crush * crush);
        }
        weight *= tri.x * tri.y * tri.z;
        indirect += weight * pr_irradiance(probe, 0, n);
        if (u_with_direct == 1) {
            direct += weight * pr_irradiance(probe, 9, n);
        }
        total += weight;
    }
    total = max(total, 1e-30);
    // A Lambertian receiver reflects albedo / pi of the irradiance.
    out_indirect = vec4(albedo / PR_PI * max(indirect / total, vec3(0.0)), 1.0);
    out_direct = vec4(albedo / PR_PI * max(direct / total, vec3(0.0)), 1.0);
}
