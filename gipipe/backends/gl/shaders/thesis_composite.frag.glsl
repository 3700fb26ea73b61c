// thesis_composite.frag.glsl: the thesis' composition and debug passes (Alisavakis 2018,
// ch. 3.3.5-3.3.6 and its appendix). colour = the image before the effect, the raster pass'
// D + rho L_dome + E; the effect is read with bilinear filtering at the pixel's uv (it may be at
// w >> downsampling).
//   SSAO (THESIS_SSDO 0): beauty = colour * ao;            debug: ao
//   SSDO (THESIS_SSDO 1): beauty = (e + colour) * ao;      debug: (e + 0.1) * ao
// Outputs: out_beauty (the debug view when u_debug is 1), out_direct = D + rho L_dome (the
// AOV "direct"), out_indirect = e (SSDO), out_ao = ao at full resolution.
// Defines: THESIS_SSDO (0/1).

uniform sampler2D u_effect;       // SSAO: ao in every channel; SSDO: (e, ao)
uniform sampler2D u_direct;
uniform sampler2D u_emission;
uniform sampler2D u_albedo;
uniform sampler2D u_depth;
uniform sampler2D u_ambient;   // the dome's E(n) / pi per pixel (lighting.DirectLighting)
uniform vec2 u_full_size;
uniform int u_debug;

layout(location = 0) out vec4 out_beauty;
layout(location = 1) out vec4 out_direct;
layout(location = 2) out vec4 out_indirect;
layout(location = 3) out vec4 out_ao;

void main() {
    ivec2 pixel = ivec2(gl_FragCoord.xy);
    vec3 direct = texelFetch(u_direct, pixel, 0).rgb
                  + texelFetch(u_albedo, pixel, 0).rgb * texelFetch(u_ambient, pixel, 0).rgb;
    vec3 colour = direct + texelFetch(u_emission, pixel, 0).rgb;
    vec4 effect = texture(u_effect, gl_FragCoord.xy / u_full_size);
    bool sky = texelFetch(u_depth, pixel, 0).x <= 0.0;
#if THESIS_SSDO
    float ao = sky ? 1.0 : effect.a;
    vec3 e = sky ? vec3(0.0) : effect.rgb;
    vec3 beauty = u_debug != 0 ? (e + 0.1) * ao : (e + colour) * ao;
#else
    float ao = sky ? 1.0 : effect.r;
    vec3 e = vec3(0.0);
    vec3 beauty = u_debug != 0 ? vec3(ao) : colour * ao;
#endif
    out_beauty = vec4(beauty, 1.0);
    out_direct = vec4(direct, 1.0);
    out_indirect = vec4(e, 1.0);
    out_ao = vec4(ao);
}
