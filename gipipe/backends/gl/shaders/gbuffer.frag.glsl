// gbuffer.frag.glsl: writes linear depth, view-space shading normal and position, albedo and
// emission (gipipe/backends/gl/gbuffer.py documents each target). Normals come from the mesh,
// never from depth. The depth test runs on gl_FragDepth = a log (perspective) or linear
// (orthographic) map of the view depth, so a [1, 1e7] clip range keeps ~1e-6 relative depth
// resolution in a 24-bit buffer; the stored depth itself is the float32 view depth.
// Defines: none.

#include "common.glsl"
#include "material_common.glsl"

in vec3 v_position;
in vec3 v_normal;
in vec2 v_uv;

uniform vec2 u_depth_range;        // (near, far) of the depth test, view units
uniform int u_orthographic;
uniform int u_double_sided;
uniform vec3 u_albedo;
uniform vec3 u_emission;           // radiance of the front face
uniform int u_has_albedo_texture;
uniform int u_has_emission_texture;
uniform sampler2D u_albedo_texture;    // rgb = value (scale and bias applied), row 0 = v 0
uniform sampler2D u_emission_texture;
uniform ivec2 u_albedo_wrap;       // per axis: 0 repeat, 1 mirror, 2 clamp, 3 black
uniform ivec2 u_emission_wrap;
uniform int u_has_normal_texture;
uniform sampler2D u_normal_texture;    // rgb = tangent-space normal (scale and bias applied)
uniform ivec2 u_normal_wrap;

layout(location = 0) out float out_depth;
layout(location = 1) out vec4 out_normal;
layout(location = 2) out vec4 out_position;
layout(location = 3) out vec4 out_albedo;
layout(location = 4) out vec4 out_emission;
layout(location = 5) out vec4 out_mapped_normal;


vec3 sample_texture(sampler2D tex, ivec2 wrap, vec2 uv) {
    bool outside = false;
    vec2 st = vec2(gp_wrap(uv.x, wrap.x, outside), gp_wrap(uv.y, wrap.y, outside));
    if (outside) return vec3(0.0);
    return textureGrad(tex, st, dFdx(uv), dFdy(uv)).rgb;
}

// The mesh normal n perturbed by a tangent-space normal map value t: (t.x, t.y, t.z) along
// (T, n x T, n), T = dp/du made orthogonal to n, the frame Mitsuba's normalmap BSDF uses, so the
// raster and the reference shade the same normals. dp/du comes from the screen-space
// derivatives of the view position and uv (Schüler, "Normal Mapping Without Precomputed
// Tangents", ShaderX5, 2006), exact per triangle for flat triangles.
vec3 gp_normal_mapped(vec3 n, vec3 t, vec3 dp_dx, vec3 dp_dy, vec2 duv_dx, vec2 duv_dy) {
    vec3 dp2perp = cross(dp_dy, n);
    vec3 dp1perp = cross(n, dp_dx);
    vec3 dp_du = dp2perp * duv_dx.x + dp1perp * duv_dy.x;
    // That is dp/du times the screen-to-surface Jacobian, whose sign flips on a back face (seen
    // mirrored): undone here, so T is dp/du on either side and a back face's mapped normal is
    // the front's reversed (main() negates it), as the reference shades it.
    dp_du *= sign(dot(cross(dp_dx, dp_dy), n));
    vec3 tangent = dp_du - n * dot(n, dp_du);
    if (dot(tangent, tangent) <= 1e-20) return n;   // no uv gradient: keep the mesh normal
    tangent = normalize(tangent);
    vec3 mapped = tangent * t.x + cross(n, tangent) * t.y + n * t.z;
    return dot(mapped, mapped) > 1e-20 ? normalize(mapped) : n;
}

void main() {
    if (gp_cut_out(v_uv)) discard;
    // Derivatives outside any branch (they are undefined in non-uniform control flow).
    vec3 dp_dx = dFdx(v_position), dp_dy = dFdy(v_position);
    vec2 duv_dx = dFdx(v_uv), duv_dy = dFdy(v_uv);
    float depth = -v_position.z;
    float near = u_depth_range.x, far = u_depth_range.y;
    gl_FragDepth = u_orthographic != 0
        ? clamp((depth - near) / (far - near), 0.0, 1.0)
        : clamp(log(max(depth, near) / near) / log(far / near), 0.0, 1.0);

    // Every back face gets the normal turned towards the viewer (the reference's AO is taken
    // about it); a single-sided one reflects nothing, as Mitsuba's one-sided BSDFs (AOV contract,
    // gipipe/backends/base.py), but still occludes.
    vec3 n = normalize(v_normal);
    // A normal map's texels are unit normals (normalised on upload); the mipmapped lookup
    // averages those under the pixel, and its length |t| < 1 says how much they spread. A
    // Lambertian surface's reflected light averaged over those normals is albedo / pi times
    // the irradiance about the mean normal t, that is |t| times that about t / |t| wherever no
    // normal turns away from the light (Toksvig 2005): so the albedo carries |t| and the
    // shading normal is t / |t|. Without it a bumpy surface seen at 20+ texels per pixel read
    // 8% brighter than the reference, which shades every sample's own normal (McUsd's grass).
    float spread = 1.0;
    vec3 mapped = n;
    if (u_has_normal_texture != 0) {
        vec3 t = sample_texture(u_normal_texture, u_normal_wrap, v_uv);
        spread = min(length(t), 1.0);
        mapped = gp_normal_mapped(n, t, dp_dx, dp_dy, duv_dx, duv_dy);
    }
    if (!gl_FrontFacing) { n = -n; mapped = -mapped; }
    vec3 albedo = u_has_albedo_texture != 0 ? sample_texture(u_albedo_texture, u_albedo_wrap, v_uv)
                                            : u_albedo;
    albedo *= spread;
    if (u_double_sided == 0 && !gl_FrontFacing) albedo = vec3(0.0);
    vec3 emission = u_has_emission_texture != 0
        ? sample_texture(u_emission_texture, u_emission_wrap, v_uv) : u_emission;
    // Emitters are one-sided (gipipe/lights.py): the back face shows no emission.
    if (!gl_FrontFacing) emission = vec3(0.0);

    out_depth = depth;
    out_normal = vec4(n, 1.0);
    out_mapped_normal = vec4(mapped, 1.0);
    out_position = vec4(v_position, 1.0);
    out_albedo = vec4(max(albedo, 0.0), gl_FrontFacing ? 1.0 : 0.5);   // w: which side is seen
    out_emission = vec4(max(emission, 0.0), 1.0);
}
