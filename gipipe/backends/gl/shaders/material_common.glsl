// material_common.glsl: texture wrap modes and the opacity test (cutouts and partial opacity)
// shared by every pass that rasterises the scene's meshes (gbuffer, shadow, bake view). The
// host sets the cutout uniforms per draw (gipipe/backends/gl/gbuffer.py: `cutout_samplers`).
// Defines: none.
//
// Partial opacity (opacityThreshold 0, opacity < 1) is screen-door transparency: a fragment of
// opacity a is kept where a passes an 8 x 8 ordered dither (Bayer), so a fraction a of the
// pixels of each 8 x 8 block (to 1/64) shows the surface and the rest what lies behind it,
// and a shadow map lets 1 - a of its texels through: the reference's stochastic transparency
// (gipipe/backends/mitsuba/presence.py) with a fixed pattern instead of random numbers. A
// cutout's opacity is 0 or 1, which the dither never changes.

uniform int u_cutout;                 // 1: the material is a cutout or partially opaque
uniform int u_has_cutout_texture;     // 0: the opacity is u_cutout_opacity everywhere
uniform sampler2D u_cutout_texture;   // r = opacity: a cutout's 0 / 1 mask (nearest) or the
                                      // partial opacity (linear)
uniform float u_cutout_opacity;       // without a texture (0: a surface cut out everywhere)
uniform int u_cutout_seed;            // per draw: shifts the dither, so that stacked surfaces
                                      // do not hide behind one another's holes
uniform ivec2 u_cutout_wrap;          // per axis: 0 repeat, 1 mirror, 2 clamp, 3 black

float gp_wrap(float c, int mode, inout bool outside) {
    if (mode == 1) return 1.0 - abs(mod(c, 2.0) - 1.0);
    if (mode == 2) return clamp(c, 0.0, 1.0);
    if (mode == 3) { outside = outside || c < 0.0 || c > 1.0; return c; }
    return fract(c);
}

// The opacity a fragment needs to be kept: (b + 0.5) / 64 for the Bayer index b of its pixel
// (the bit-reversed interleave of x ^ y and y), in (0, 1).
float gp_presence_threshold() {
    ivec2 p = (ivec2(gl_FragCoord.xy) + ivec2(3, 5) * u_cutout_seed) & 7;
    int x = p.x ^ p.y, y = p.y;
    int b = ((x & 1) << 5) | ((y & 1) << 4) | ((x & 2) << 2) | ((y & 2) << 1)
            | ((x & 4) >> 1) | ((y & 4) >> 2);
    return (float(b) + 0.5) / 64.0;
}

// Whether the surface is absent at uv (the fragment is discarded, as rays pass through it in
// the reference and the bake). Outside a "black" texture the opacity reads 0: cut out.
bool gp_cut_out(vec2 uv) {
    if (u_cutout == 0) return false;
    if (u_has_cutout_texture == 0) return u_cutout_opacity < gp_presence_threshold();
    bool outside = false;
    vec2 st = vec2(gp_wrap(uv.x, u_cutout_wrap.x, outside), gp_wrap(uv.y, u_cutout_wrap.y, outside));
    return outside || texture(u_cutout_texture, st).r < gp_presence_threshold();
}
