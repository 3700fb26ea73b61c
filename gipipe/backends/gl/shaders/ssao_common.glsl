// ssao_common.glsl: code shared by the SSAO and SSDO sampling passes (ssao.frag.glsl,
// ssdo.frag.glsl). Functions carry the prefix ss_, uniforms u_ (as in common.glsl).
//
// Both passes run at the AO resolution (the G-buffer's, or 1/2, 1/4 of it when downsampling):
// u_position / u_normal are then the downsampled targets of ssao_downsample.frag.glsl, and a
// view-space point is looked up by projecting it with the G-buffer's projection (the camera's,
// for its rigid frame: see gbuffer.py) and reading the nearest texel: no
// interpolation across silhouettes.
// Defines: none read here.

#include "common.glsl"

uniform sampler2D u_position;   // RGBA32F view-space position (world units), w = 1 on geometry
uniform sampler2D u_normal;     // RGBA32F view-space unit normal, w = 1 on geometry
uniform sampler2D u_noise;      // RGBA32F tile of random unit vectors (xyz), NOISE x NOISE texels
uniform mat4 u_projection;      // clip-from-view of the G-buffer (gbuffer.GBuffer.projection)
uniform ivec2 u_size;           // size of the AO-resolution target, pixels

// The texel of the AO-resolution target that sees view-space point p; false when p is behind
// the camera or projects outside the image (such a sample carries no information: the passes
// leave it out of the average instead of reading a clamped border texel, which would darken
// the image border).
bool ss_project(vec3 p, out ivec2 texel) {
    vec4 clip = u_projection * vec4(p, 1.0);
    if (clip.w <= 0.0) return false;
    vec2 uv = clip.xy / clip.w * 0.5 + 0.5;
    if (any(lessThan(uv, vec2(0.0))) || any(greaterThanEqual(uv, vec2(1.0)))) return false;
    texel = min(ivec2(uv * vec2(u_size)), u_size - 1);
    return true;
}

// The random vector of a pixel: the noise tile repeats over the image, mirrored about its
// vertical centre line (column x and column width-1-x read the same texel, with x negated).
// With a kernel made of mirror pairs (gipipe.backends.gl.screen_space.sample_kernel) this makes a
// left-right symmetric scene give a left-right symmetric AO image, at odd and even widths.
vec3 ss_noise(ivec2 pixel) {
    int size = textureSize(u_noise, 0).x;
    int mirrored = u_size.x - 1 - pixel.x;
    bool right_half = pixel.x > mirrored;
    ivec2 cell = ivec2(right_half ? mirrored : pixel.x, pixel.y) % size;
    vec3 r = texelFetch(u_noise, cell, 0).xyz;
    return right_half ? vec3(-r.x, r.yz) : r;
}

// True when view-space point s is hidden by the visible surface point q (normal n) of its texel:
// s lies behind q's tangent plane by more than bias (world units). For a plane this is exact,
// whereas comparing s's depth with the depth stored at the texel centre is off by up to half a
// texel's footprint, which at grazing angles makes a lone plane occlude itself.
bool ss_faces_camera(vec3 q, vec3 n) {
    vec3 to_camera = u_projection[3][3] != 0.0 ? vec3(0.0, 0.0, 1.0) : -q;
    return dot(n, to_camera) >= 0.0;
}

bool ss_hidden(vec3 s, vec3 q, vec3 n, float bias) {
    if (!ss_faces_camera(q, n)) n = -n;          // a single-sided face seen from behind
    return dot(n, s - q) < -bias;
}

// Sender radiance of the SSDO bounce, the light a sender pixel sends towards P (ssdo.py,
// setting "sender"): 0 "reflected" = direct + rho L_dome (emitters are lights in gipipe, so
// their light on P is already direct); 1 "direct+emission"; 2 "thesis": (C_diffuse + C_direct)
// * C_direct with C_direct = direct + emission (thesis ch. 3.3.4).
vec3 ss_sender_radiance(vec3 direct, vec3 emission, vec3 albedo, vec3 ambient, int mode) {
    if (mode == 1) return direct + emission;
    if (mode == 2) return (albedo + direct + emission) * (direct + emission);
    return direct + albedo * ambient;
}

// Key of a pixel for the geometry-aware blur and upsample (blur.frag.glsl):
// (linear view depth, normal.x, normal.y, 1); depth 0 marks the background.
vec4 ss_key(vec4 position, vec3 normal) {
    return position.w > 0.5 ? vec4(-position.z, normal.xy, 1.0) : vec4(0.0);
}
