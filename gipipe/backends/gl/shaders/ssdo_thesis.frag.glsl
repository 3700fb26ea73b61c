// ssdo_thesis.frag.glsl: the thesis' SSDO pass exactly as its appendix computes it (Alisavakis
// 2018, shader "Dissertation/SSDO", after Ritschel et al. 2009), at full resolution. Per pixel
// (normal n, depth d, position P, albedo c), per kernel sample k_j (th_kernel), w_j = k_j / |k_j|:
//   illumination sample at uv + k.xy (R_i / d): albedo c_s, light L_s, normal n_s, position P_s;
//       e += (c_s + L_s) L_s s_i cos1 cos2 / (|s_d (P_s - P)|^2 + o_d),
//       cos1 = clamp(dot(n_s, -w_j), 0, 1), cos2 = clamp(dot(n, w_j), 0, 1);
//   AO sample at uv + k.xy (R_a / d): occ_j as the SSAO's (th_occlusion, radius R_a), lowered by
//       the light L_a there: ao += 1 - occ_j (1 - L_a.r) (the thesis' scalar keeps the red
//       component of that colour expression);
//   then ao /= N, e = c e s_e / N.
// The light buffer L (Unity's GBuffer3, lighting + emission) is the raster pass' image:
// L = D + rho L_dome + E (th_light; gipipe/backends/gl/thesis.py says why).
// Output: out_effect = (e, ao^p); (0, 0, 0, 1) on the sky. THESIS_KERNEL_OUT as in
// ssao_thesis.frag.glsl.
// Defines: SAMPLE_COUNT (int), THESIS_KERNEL_OUT (0/1).

#include "thesis_common.glsl"

uniform sampler2D u_position;     // RGBA32F view-space position (world units)
uniform sampler2D u_albedo;
uniform sampler2D u_direct;       // the raster pass' direct light D (dome excluded)
uniform sampler2D u_emission;     // E; the dome's radiance on the sky
uniform sampler2D u_ambient;      // the dome's E(n) / pi per pixel (lighting.DirectLighting)
uniform float u_indirect_radius;  // R_i, world units
uniform float u_radius;           // R_a, world units
uniform float u_bias;
uniform float u_power;
uniform float u_indirect_scale;   // s_i
uniform float u_environment_scale;  // s_e
uniform float u_distance_scale;   // s_d
uniform float u_distance_offset;  // o_d, world units^2
uniform int u_kernel_index;

layout(location = 0) out vec4 out_effect;
#if THESIS_KERNEL_OUT
layout(location = 1) out vec4 out_kernel;
#endif

vec3 th_light(ivec2 texel) {
    vec3 albedo = texelFetch(u_albedo, texel, 0).rgb;
    return texelFetch(u_direct, texel, 0).rgb + albedo * texelFetch(u_ambient, texel, 0).rgb
           + texelFetch(u_emission, texel, 0).rgb;
}

void main() {
    ivec2 pixel = ivec2(gl_FragCoord.xy);
    vec2 uv = gl_FragCoord.xy / u_full_size;
    float raw = texelFetch(u_depth, pixel, 0).x;
#if THESIS_KERNEL_OUT
    out_kernel = vec4(0.0);
#endif
    if (raw <= 0.0) {
        out_effect = vec4(0.0, 0.0, 0.0, 1.0);
        return;
    }
    float d = raw;
    vec3 n = normalize(th_normal(uv));
    vec3 P = texelFetch(u_position, pixel, 0).xyz;
    vec3 c = texelFetch(u_albedo, pixel, 0).rgb;
    vec3 e = vec3(0.0);
    float ao = 0.0;
    for (int j = 0; j < SAMPLE_COUNT; ++j) {
        vec3 k = th_kernel(uv, j, SAMPLE_COUNT, n);
#if THESIS_KERNEL_OUT
        if (j == u_kernel_index) out_kernel = vec4(k, 0.0);
#endif
        vec3 w = normalize(k);
        // ---- indirect illumination sample ----
        ivec2 ti = th_texel(uv + k.xy * (u_indirect_radius / d));
        vec3 light_s = th_light(ti);
        vec3 sender = (texelFetch(u_albedo, ti, 0).rgb + light_s) * light_s;
        vec3 n_s = texelFetch(u_normal, ti, 0).xyz;
        vec3 offset = u_distance_scale * (texelFetch(u_position, ti, 0).xyz - P);
        float dist2 = dot(offset, offset) + u_distance_offset;
        float cos1 = clamp(dot(n_s, -w), 0.0, 1.0);
        float cos2 = clamp(dot(n, w), 0.0, 1.0);
        e += sender * u_indirect_scale * cos1 * cos2 / dist2;
        // ---- occlusion sample ----
        vec2 uv_a = uv + k.xy * (u_radius / d);
        float occ = th_occlusion(n, k, u_radius, d, th_depth(uv_a), u_bias);
        ao += 1.0 - occ * (1.0 - th_light(th_texel(uv_a)).r);
    }
    ao /= float(SAMPLE_COUNT);
    e = c * e * u_environment_scale / float(SAMPLE_COUNT);
    out_effect = vec4(e, pow(max(ao, 0.0), u_power));
}
