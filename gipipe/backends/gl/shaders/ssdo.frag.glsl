// ssdo.frag.glsl: screen-space directional occlusion and one indirect bounce (Ritschel, Grosch &
// Seidel 2009, "Approximating Dynamic Global Illumination in Image Space", sec. 3; thesis
// Alisavakis 2018, ch. 3.2.3 and 3.3.4).
//
// Sampling as in ssao.frag.glsl (the thesis builds SSDO on its SSAO): kernel points reflected
// about the pixel's random vector and flipped into N's hemisphere. A sample point s = P + r k is
// occluded when the visible surface Q at its pixel hides it (ss_hidden: s behind Q's tangent
// plane) and Q lies within the radius of P.
//   Directional occlusion (paper eq. 1): light arrives from the unoccluded directions only. The
//     only distant light a screen-space pass can occlude in gipipe is the constant dome, for which
//     eq. 1 reduces to the cosine-weighted visibility ao = sum V_i cos_i / sum cos_i (1 =
//     unoccluded); composite.frag.glsl multiplies the dome's reflected radiance by it.
//   Indirect bounce (paper eq. 2), over the occluded samples of the indirect radius r_ind:
//     L_ind = rho / pi * sum_i L_s * A_s * cos(theta_s) * cos(theta_r) / d^2,
//     A_s = pi r_ind^2 / N,
//     d clamped below by u_min_distance (gipipe's guard against the 1/d^2 blow-up), senders
//     facing away (cos(theta_s) <= 0) rejected, and the senders' summed form factor capped at 1 - ao (energy
//     conservation, see the end of the bounce loop). L_s, the sender's outgoing radiance, comes from the
//     raster pass (ss_sender_radiance; ssdo.py explains the three choices).
//     This pass writes the sum without rho (rho is applied after the blur, so textures stay sharp).
//
// Outputs: out_effect = (sum L_s A_s cos cos / (pi d^2) (rgb), ao (a)); (0, 0, 0, 1) on the sky.
//          out_key    = ss_key (linear depth, normal.xy, 1) for the blur and the upsample.
//          Without the bounce: out_effect = (ao, depth, normal.xy) packed like ssao.frag.glsl's
//          (the blur then reads one texel per tap), no out_key.
// Defines: SAMPLE_COUNT (int), SSDO_BOUNCE (0/1: compute the indirect bounce at all),
//          SSDO_LAYERS (1, or 2: a second depth layer from ssdo_peel.frag.glsl, full resolution),
//          SSDO_SENDER_FETCH (1: sender radiance from u_direct, u_emission, u_albedo at the
//          sender's texel; 0: u_direct holds it, precomputed by ssao_downsample.frag.glsl).

#include "ssao_common.glsl"

uniform vec3 u_kernel[SAMPLE_COUNT];
uniform float u_radius;            // AO radius, world units
uniform float u_indirect_radius;   // indirect radius r_ind, world units
uniform float u_depth_bias;        // occlusion test tolerance, world units
uniform float u_min_distance;      // lower clamp of d in 1/d^2, world units
uniform sampler2D u_direct;        // RGBA32F raster direct light (or the sender radiance)
uniform sampler2D u_emission;
uniform sampler2D u_albedo;
uniform sampler2D u_ambient;       // the dome's E(n) / pi per pixel (lighting.DirectLighting)
uniform int u_sender_mode;         // ss_sender_radiance's mode
#if SSDO_LAYERS == 2
uniform sampler2D u_position2;     // the second depth layer (ssdo_peel.frag.glsl), full resolution
uniform sampler2D u_normal2;
uniform sampler2D u_direct2;       // its raster direct light
uniform sampler2D u_emission2;
uniform sampler2D u_albedo2;
uniform sampler2D u_ambient2;
#endif

// The geometric factor of eq. 2 for a sender at Q (normal n_q) seen from P (normal N):
// cos(theta_s) cos(theta_r) / max(d, d_min)^2; 0 beyond the radius or when either faces away.
float sender_weight(vec3 P, vec3 N, vec3 Q, vec3 n_q) {
    vec3 D = Q - P;
    float dist = length(D);
    if (dist > u_indirect_radius || dist <= 1e-6 * u_indirect_radius) return 0.0;
    vec3 w = D / dist;
    float cos_r = dot(N, w);
    float cos_s = -dot(n_q, w);
    if (cos_r <= 0.0 || cos_s <= 0.0) return 0.0;     // back-facing sender
    return cos_s * cos_r / max(dist * dist, u_min_distance * u_min_distance);
}

vec3 sender_radiance(sampler2D direct, sampler2D emission, sampler2D albedo, sampler2D ambient,
                     ivec2 texel) {
#if SSDO_SENDER_FETCH
    return ss_sender_radiance(texelFetch(direct, texel, 0).rgb, texelFetch(emission, texel, 0).rgb,
                              texelFetch(albedo, texel, 0).rgb, texelFetch(ambient, texel, 0).rgb,
                              u_sender_mode);
#else
    return texelFetch(direct, texel, 0).rgb;
#endif
}

layout(location = 0) out vec4 out_effect;
layout(location = 1) out vec4 out_key;

void main() {
    ivec2 pixel = ivec2(gl_FragCoord.xy);
    vec4 P = texelFetch(u_position, pixel, 0);
    if (P.w < 0.5) {
        out_effect = SSDO_BOUNCE != 0 ? vec4(0.0, 0.0, 0.0, 1.0) : vec4(1.0, 0.0, 0.0, 0.0);
        out_key = vec4(0.0);
        return;
    }
    vec3 N = normalize(texelFetch(u_normal, pixel, 0).xyz);
    vec3 r = ss_noise(pixel);

    // ---- Directional occlusion (eq. 1) ----------------------------------------------------------
    float visible = 0.0, total = 0.0;
    for (int i = 0; i < SAMPLE_COUNT; ++i) {
        vec3 k = reflect(u_kernel[i], r);
        if (dot(k, N) < 0.0) k = -k;
        vec3 s = P.xyz + u_radius * k;
        ivec2 texel;
        if (!ss_project(s, texel)) continue;
        float cos_i = dot(N, normalize(k));
        total += cos_i;
        vec4 Q = texelFetch(u_position, texel, 0);
        bool hidden = Q.w > 0.5 && texel != pixel
                      && ss_hidden(s, Q.xyz, texelFetch(u_normal, texel, 0).xyz, u_depth_bias);
#if SSDO_LAYERS == 2
        // Occluded only inside the volume between the two layers (paper sec. 3.3): behind the
        // second layer too, s is in free space behind the object. Inside it s is within the
        // radius by construction, so no range check is needed. The second layer closes a volume
        // only when it is a back face (an object's far side); otherwise (nothing behind, or an
        // open surface such as a lone quad in front of a wall) the first layer is taken as
        // infinitely thick, as with one layer, and the range check keeps it from casting halos.
        vec4 Q2 = texelFetch(u_position2, texel, 0);
        vec3 n_q2 = texelFetch(u_normal2, texel, 0).xyz;
        bool closed = Q2.w > 0.5 && !ss_faces_camera(Q2.xyz, n_q2);
        bool occluded = hidden && (closed ? !ss_hidden(s, Q2.xyz, n_q2, u_depth_bias)
                                          : distance(Q.xyz, P.xyz) <= u_radius);
#else
        bool occluded = hidden && distance(Q.xyz, P.xyz) <= u_radius;
#endif
        if (!occluded) visible += cos_i;
    }
    float ao = total > 0.0 ? visible / total : 1.0;

    // ---- Indirect bounce (eq. 2) ----------------------------------------------------------------
    vec3 bounce = vec3(0.0);
#if SSDO_BOUNCE
    // A_s / pi = r_ind^2 / N (the receiver's rho is applied in composite.frag.glsl).
    float disk = u_indirect_radius * u_indirect_radius / float(SAMPLE_COUNT);
    float form_factor = 0.0;          // sum of the senders' A_s cos cos / (pi d^2)
    for (int i = 0; i < SAMPLE_COUNT; ++i) {
        vec3 k = reflect(u_kernel[i], r);
        if (dot(k, N) < 0.0) k = -k;
        vec3 s = P.xyz + u_indirect_radius * k;
        ivec2 texel;
        if (!ss_project(s, texel)) continue;
        vec4 Q = texelFetch(u_position, texel, 0);
        if (Q.w < 0.5 || texel == pixel) continue;
        vec3 n_q = texelFetch(u_normal, texel, 0).xyz;
        if (!ss_hidden(s, Q.xyz, n_q, u_depth_bias)) continue;   // s is visible: no sender
        float weight = sender_weight(P.xyz, N, Q.xyz, n_q);
#if SSDO_LAYERS == 2
        vec4 Q2 = texelFetch(u_position2, texel, 0);
        vec3 n_q2 = texelFetch(u_normal2, texel, 0).xyz;
        bool closed = Q2.w > 0.5 && !ss_faces_camera(Q2.xyz, n_q2);   // as in the AO loop
        if (closed && ss_hidden(s, Q2.xyz, n_q2, u_depth_bias)) continue;  // behind the object
        if (weight > 0.0) {
            bounce += weight * disk
                * sender_radiance(u_direct, u_emission, u_albedo, u_ambient, texel);
            form_factor += weight * disk;
        } else if (closed) {
            // The first layer faces away from P: the second (e.g. an object's back face
            // towards P) is the sender the paper's depth peeling recovers.
            float weight2 = sender_weight(P.xyz, N, Q2.xyz, n_q2) * disk;
            bounce += weight2
                * sender_radiance(u_direct2, u_emission2, u_albedo2, u_ambient2, texel);
            form_factor += weight2;
        }
#else
        if (weight > 0.0) {
            bounce += weight * disk
                * sender_radiance(u_direct, u_emission, u_albedo, u_ambient, texel);
            form_factor += weight * disk;
        }
#endif
    }
    // Energy cap: the senders together may cover at most the part of the hemisphere eq. 1 took
    // from the distant light, 1 - ao. Without it the sum is unbounded: with d clamped at 0.1
    // r_ind one sender disk alone has a form factor of up to 100 / N, and in crevices of the
    // white furnace (stages/hard/white_furnace.usda, exact radiance 1) beauty = ao + bounce
    // reached 2.4. Capped, beauty <= rho (ao L_dome + (1 - ao) max L_s): no energy is created.
    // Cost: point samples undercount occlusion next to a wall (1 - ao is too small there), so the
    // bounce near a lit wall is about 1/4 of the one-bounce answer (tests/test_ssdo.py).
    if (form_factor > 1.0 - ao) bounce *= (1.0 - ao) / form_factor;
#endif
#if SSDO_BOUNCE
    out_effect = vec4(bounce, ao);
    out_key = ss_key(P, N);
#else
    out_effect = vec4(ao, ss_key(P, N).xyz);   // packed as ssao.frag.glsl's: a cheaper blur
#endif
}
