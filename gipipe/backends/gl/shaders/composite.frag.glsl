// composite.frag.glsl: the composition pass of SSAO and SSDO (thesis ch. 3.3.5).
// D = the raster pass' direct light (shadowed, dome excluded), E = emission, A = rho E_dome(n)/pi
// (the dome's reflected radiance, rho L_dome for a constant dome), L_ind = rho * effect.rgb (SSDO's
// bounce; ssdo.frag.glsl leaves rho out so it is applied after the blur), ao = the effect's AO.
//   u_mode 1, "thesis": the original image times the occlusion, SSDO's indirect added first:
//       direct = D + A,        beauty = (direct + E + L_ind) * ao
//   u_mode 0, "ambient": occlusion applies to the dome light only (the others are shadowed):
//       direct = D + A * ao,   beauty = direct + E + L_ind
// With downsampling the effect is the blurred low-resolution one (gipipe computes the AO itself
// at the reduced resolution, where the thesis reduces only its blur targets) and is upsampled
// here with the depth-aware
// weights of upsample_common.glsl; the pass then also writes the upsampled AO (the `ao` AOV),
// so no separate full-resolution upsample pass runs.
// Outputs (only those the plan reads; the host numbers them): out_beauty; out_direct (the AOV
// "direct"); out_indirect (L_ind); out_ao. The sky keeps D + E and AO 1.
// Defines: PACKED_KEY (1: SSAO's (ao, key) effect, no indirect; 0: SSDO's (indirect/rho, ao)),
//          COMPOSITE_UPSAMPLE (0: u_effect is at full resolution; 1: u_source and u_key are at
//          the AO resolution, upsample_common.glsl),
//          DIRECT_LOCATION, INDIRECT_LOCATION, AO_LOCATION (output locations, -1 = not written).

#if COMPOSITE_UPSAMPLE
#include "upsample_common.glsl"
#else
uniform sampler2D u_depth;       // full-resolution G-buffer: R32F linear depth, 0 = sky
#endif

uniform sampler2D u_effect;      // full resolution, blurred (without COMPOSITE_UPSAMPLE)
uniform sampler2D u_direct;
uniform sampler2D u_emission;
uniform sampler2D u_albedo;
uniform sampler2D u_ambient;     // the dome's E(n) / pi per pixel (lighting.DirectLighting.ambient)
uniform int u_mode;

layout(location = 0) out vec4 out_beauty;
#if DIRECT_LOCATION >= 0
layout(location = DIRECT_LOCATION) out vec4 out_direct;
#endif
#if INDIRECT_LOCATION >= 0
layout(location = INDIRECT_LOCATION) out vec4 out_indirect;
#endif
#if AO_LOCATION >= 0
layout(location = AO_LOCATION) out vec4 out_ao;
#endif

void write_outputs(vec3 beauty, vec3 direct, vec3 indirect, float ao) {
    out_beauty = vec4(beauty, 1.0);
#if DIRECT_LOCATION >= 0
    out_direct = vec4(direct, 1.0);
#endif
#if INDIRECT_LOCATION >= 0
    out_indirect = vec4(indirect, 1.0);
#endif
#if AO_LOCATION >= 0
    out_ao = vec4(ao);
#endif
}

void main() {
    ivec2 pixel = ivec2(gl_FragCoord.xy);
    vec3 direct = texelFetch(u_direct, pixel, 0).rgb;
    vec3 emission = texelFetch(u_emission, pixel, 0).rgb;
    float depth = texelFetch(u_depth, pixel, 0).x;
    if (depth <= 0.0) {
        write_outputs(direct + emission, direct, vec3(0.0), 1.0);
        return;
    }
#if COMPOSITE_UPSAMPLE
    vec4 effect = ss_upsample(pixel, depth);
#else
    vec4 effect = texelFetch(u_effect, pixel, 0);
#endif
    vec3 albedo = texelFetch(u_albedo, pixel, 0).rgb;
#if PACKED_KEY
    float ao = effect.x;
    vec3 indirect = vec3(0.0);
#else
    float ao = effect.w;
    vec3 indirect = albedo * effect.rgb;
#endif
    vec3 ambient = albedo * texelFetch(u_ambient, pixel, 0).rgb;
    vec3 lit = u_mode == 1 ? direct + ambient : direct + ambient * ao;
    vec3 beauty = u_mode == 1 ? (lit + emission + indirect) * ao : lit + emission + indirect;
    write_outputs(beauty, lit, indirect, ao);
}
