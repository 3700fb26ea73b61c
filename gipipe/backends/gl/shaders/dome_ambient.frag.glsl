// dome_ambient.frag.glsl: the dome lights' irradiance over pi at each pixel's normal,
// ambient(n) = E(n) / pi, from nine spherical-harmonic coefficients in world space
// (Ramamoorthi and Hanrahan 2001, eq. 13; `gipipe.lights.dome_ambient_sh` prefilters them).
// A constant dome L gives L everywhere; the sky (normal w = 0) gets 0. The real-time backends
// multiply it by albedo for the dome's reflected radiance (and by AO where they occlude it).
// Defines: none.

uniform sampler2D u_normal;       // RGBA32F view-space unit normal, w = 1 on geometry
uniform mat3 u_world_from_view;   // rotation of the G-buffer's (camera-relative) view frame
uniform vec3 u_sh[9];             // E / pi coefficients, world space (lights.dome_ambient_sh)

out vec4 out_ambient;

void main() {
    vec4 n_view = texelFetch(u_normal, ivec2(gl_FragCoord.xy), 0);
    if (n_view.w <= 0.0) {
        out_ambient = vec4(0.0);
        return;
    }
    vec3 n = normalize(u_world_from_view * n_view.xyz);
    // The real basis in the order of gipipe.scene.lights.sh9: 1, y, z, x, xy, yz, 3z^2 - 1,
    // xz, x^2 - y^2.
    vec3 ambient = 0.282095 * u_sh[0]
        + 0.488603 * (n.y * u_sh[1] + n.z * u_sh[2] + n.x * u_sh[3])
        + 1.092548 * (n.x * n.y * u_sh[4] + n.y * n.z * u_sh[5] + n.x * n.z * u_sh[7])
        + 0.315392 * (3.0 * n.z * n.z - 1.0) * u_sh[6]
        + 0.546274 * (n.x * n.x - n.y * n.y) * u_sh[8];
    out_ambient = vec4(max(ambient, vec3(0.0)), 1.0);
}
