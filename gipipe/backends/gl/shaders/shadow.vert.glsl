// shadow.vert.glsl: renders one shadow view (an orthographic view of a DistantLight, or one cube
// face of a light sample point) of the recentred scene (gipipe/backends/gl/lighting.py).
// Defines: none.

in vec3 in_position;
in vec2 in_uv;               // primvars:st, for the cutout test

uniform mat4 u_model_view;   // local -> light view (world units), composed in float64
uniform mat4 u_projection;

out vec3 v_view;
out vec2 v_uv;

void main() {
    vec4 p = u_model_view * vec4(in_position, 1.0);
    v_view = p.xyz;
    v_uv = in_uv;
    gl_Position = u_projection * p;
}
