// ssao_downsample.frag.glsl: the G-buffer at 1/DOWNSAMPLE_FACTOR resolution for the SSAO/SSDO
// passes. Each low-resolution texel takes *one* full-resolution texel of its block, the nearest
// to the camera (thin foreground geometry survives; positions and normals are never averaged
// across a silhouette). Outputs its position, normal and, for the SSDO bounce, its sender
// radiance (ss_sender_radiance).
// The pick reads the R32F linear depth (-position.z, 0 on the sky: the same order as the
// positions), 2x2 texels per textureGather, and only the picked texel's position and normal:
// per texel of the block an RGBA32F position fetch cost more than the rest of the pass.
// Defines: DOWNSAMPLE_FACTOR (2 or 4), DOWNSAMPLE_RADIANCE (0/1).

#include "ssao_common.glsl"

// u_position, u_normal (ssao_common.glsl) are the full-resolution G-buffer targets here.
uniform sampler2D u_depth;      // full-resolution R32F linear depth, 0 on the sky; clamped edges
uniform sampler2D u_direct;
uniform sampler2D u_emission;
uniform sampler2D u_albedo;
uniform sampler2D u_ambient;    // the dome's E(n) / pi per pixel (lighting.DirectLighting)
uniform int u_sender_mode;

layout(location = 0) out vec4 out_position;
layout(location = 1) out vec4 out_normal;
#if DOWNSAMPLE_RADIANCE
layout(location = 2) out vec4 out_radiance;
#endif

const int F = DOWNSAMPLE_FACTOR;

void main() {
    ivec2 low = ivec2(gl_FragCoord.xy);
    ivec2 full = textureSize(u_depth, 0);
    // Depths of the block, row by row. Texels past the image's edge (odd sizes) read as their
    // clamped neighbour inside the block, the same texel the pick then fetches.
    float depth[F * F];
    for (int gy = 0; gy < F; gy += 2) {
        for (int gx = 0; gx < F; gx += 2) {
            vec2 corner = (vec2(low * F + ivec2(gx, gy)) + 1.0) / vec2(full);
            vec4 g = textureGather(u_depth, corner, 0);  // x (0,1), y (1,1), z (1,0), w (0,0)
            depth[gy * F + gx] = g.w;
            depth[gy * F + gx + 1] = g.z;
            depth[(gy + 1) * F + gx] = g.x;
            depth[(gy + 1) * F + gx + 1] = g.y;
        }
    }
    // Ties (a row of a floor has one depth) go to the block's outer side in each image half, so
    // a left-right symmetric scene downsamples symmetrically at even widths.
    bool right_half = low.x > full.x / F - 1 - low.x;
    ivec2 best = ivec2(-1);
    float best_depth = 3.4e38;
    for (int dy = 0; dy < F; ++dy) {
        for (int i = 0; i < F; ++i) {
            int dx = right_half ? F - 1 - i : i;
            float d = right_half ? depth[dy * F + F - 1 - i] : depth[dy * F + i];
            if (d > 0.0 && d < best_depth) {
                best_depth = d;
                best = ivec2(dx, dy);
            }
        }
    }
    if (best.x < 0) {
        out_position = vec4(0.0);
        out_normal = vec4(0.0);
#if DOWNSAMPLE_RADIANCE
        out_radiance = vec4(0.0);
#endif
        return;
    }
    ivec2 texel = min(low * F + best, full - 1);
    out_position = texelFetch(u_position, texel, 0);
    out_normal = texelFetch(u_normal, texel, 0);
#if DOWNSAMPLE_RADIANCE
    out_radiance = vec4(ss_sender_radiance(texelFetch(u_direct, texel, 0).rgb,
                                           texelFetch(u_emission, texel, 0).rgb,
                                           texelFetch(u_albedo, texel, 0).rgb,
                                           texelFetch(u_ambient, texel, 0).rgb,
                                           u_sender_mode), 1.0);
#endif
}
