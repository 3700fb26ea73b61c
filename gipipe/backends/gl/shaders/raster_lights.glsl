// raster_lights.glsl: exact unshadowed irradiance E at a point p with unit normal n (view space,
// world units) from the area lights of gipipe/lights.py. Each returns E / L (multiply by the
// emitter's radiance L), so that outgoing radiance is albedo / pi * L * result * visibility.
// Python mirrors of every function (gipipe/backends/gl/lighting.py) are what the tests check
// against brute-force integration. Defines: none.
//
//   polygon  Lambert (1760): E / L = 1/2 * sum_i theta_i * dot(n, normalize(v_i x v_i+1)),
//            v_i the unit directions to the vertices, after clipping the polygon to the
//            upper hemisphere of n (Sutherland-Hodgman), so it is exact everywhere.
//   sphere   Snyder (1996), "Area light sources for real-time graphics", in the form of
//            Lagarde & de Rousiers (2014, "Moving Frostbite to PBR", eq. 46): exact, including
//            a sphere cut by the horizon.
//   disk     the irradiance vector of a uniform disk (Howell's catalogue, parallel and
//            perpendicular differential elements; exact where the disk lies above the horizon);
//            a disk cut by the horizon falls back to a GP_DISK_EDGES-gon through Lambert.

#define GP_MAX_POLYGON 8
#define GP_DISK_EDGES 64

// theta * unit(v1 x v2) for unit v1, v2, robust for small angles (atan2 instead of acos).
vec3 gp_edge_integral(vec3 v1, vec3 v2) {
    vec3 c = cross(v1, v2);
    float s = length(c);
    return s > 1e-12 ? c * (atan(s, dot(v1, v2)) / s) : vec3(0.0);
}

// Lambert's formula for the planar polygon in gp_polygon[0 .. count) (vertices relative to the
// shading point, any winding), clipped to the hemisphere dot(n, v) >= 0. Returns E / L >= 0.
// The polygon lives in a global array: llvmpipe copies array arguments, which costs more than
// the formula itself.
vec3 gp_polygon[GP_MAX_POLYGON];

float gp_polygon_irradiance(int count, vec3 n) {
    bool above = true;
    for (int i = 0; i < count; ++i) above = above && dot(n, gp_polygon[i]) >= 0.0;
    vec3 sum = vec3(0.0);
    if (above) {   // the common case: nothing to clip
        vec3 first = normalize(gp_polygon[0]);
        vec3 prev = first;
        for (int i = 1; i < count; ++i) {
            vec3 cur = normalize(gp_polygon[i]);
            sum += gp_edge_integral(prev, cur);
            prev = cur;
        }
        sum += gp_edge_integral(prev, first);
        return 0.5 * abs(dot(n, sum));
    }
    // Sutherland-Hodgman against the horizon plane, edge by edge.
    vec3 first = vec3(0.0), prev = vec3(0.0);
    int kept = 0;
    for (int i = 0; i < count; ++i) {
        vec3 a = gp_polygon[i], b = gp_polygon[i + 1 < count ? i + 1 : 0];
        float da = dot(n, a), db = dot(n, b);
        for (int k = 0; k < 2; ++k) {
            vec3 x;
            if (k == 0) { if (da < 0.0) continue; x = a; }
            else { if ((da >= 0.0) == (db >= 0.0)) continue; x = mix(a, b, da / (da - db)); }
            x = normalize(x);
            if (kept == 0) first = x; else sum += gp_edge_integral(prev, x);
            prev = x;
            ++kept;
        }
    }
    if (kept < 3) return 0.0;
    sum += gp_edge_integral(prev, first);
    return 0.5 * abs(dot(n, sum));
}

// Sphere of radius r whose centre is at c (relative to the shading point).
float gp_sphere_irradiance(vec3 c, float r, vec3 n) {
    float d2 = dot(c, c);
    if (d2 <= r * r) return gp_PI;  // inside the emitter: the whole hemisphere
    float sin_sigma2 = r * r / d2;
    float cos_theta = clamp(dot(n, c) * inversesqrt(d2), -1.0, 1.0);
    if (cos_theta * cos_theta > sin_sigma2)  // wholly above (or wholly below) the horizon
        return gp_PI * sin_sigma2 * max(cos_theta, 0.0);
    float sin_theta = sqrt(max(1.0 - cos_theta * cos_theta, 0.0));
    float x = sqrt(max(1.0 / sin_sigma2 - 1.0, 0.0));
    float y = -x * cos_theta / max(sin_theta, 1e-12);
    float sin_theta_sqrt_y = sin_theta * sqrt(max(1.0 - y * y, 0.0));
    float e = (cos_theta * acos(clamp(y, -1.0, 1.0)) - x * sin_theta_sqrt_y) * sin_sigma2
              + atan(sin_theta_sqrt_y, x);
    return max(e, 0.0);
}

// Disk: centre c (relative to the shading point), unit normal nd along which it emits (one-
// sided), half-axis vectors u, v (|u| = |v| = r for a circular disk).
float gp_disk_irradiance(vec3 c, vec3 nd, vec3 u, vec3 v, vec3 n) {
    vec3 d = -c;                      // shading point relative to the disk centre
    float h = dot(d, nd);             // height above the emitting side
    if (h <= 0.0) return 0.0;         // behind a one-sided emitter
    float ru = length(u), rv = length(v);
    float reach = ru * length(n - dot(n, nd) * nd);  // lowest point of the rim below c along n
    bool circular = abs(ru - rv) <= 1e-4 * ru;
    if (circular && dot(n, c) - reach > 0.0) {
        // Above the horizon: E / L = pi * (F_par * dot(n, -nd) + F_perp * dot(n, -rho_hat)),
        // in forms that stay finite on the axis (l -> 0).
        float r2 = ru * ru;
        vec3 rho = d - h * nd;
        float l = length(rho);
        float a = l * l + h * h + r2;
        float b = sqrt(max(a * a - 4.0 * r2 * l * l, 0.0));
        float f_par = r2 * (1.0 - 2.0 * l * l / (a + b)) / b;
        float f_perp = 2.0 * h * r2 * l / (b * (a + b));
        vec3 rho_hat = l > 0.0 ? rho / l : vec3(0.0);
        return max(gp_PI * (f_par * dot(n, -nd) + f_perp * dot(n, -rho_hat)), 0.0);
    }
    // Cut by the horizon (or elliptical): an area-preserving polygon through Lambert, clipped.
    float grow = sqrt((2.0 * gp_PI / GP_DISK_EDGES) / sin(2.0 * gp_PI / GP_DISK_EDGES));
    vec3 sum = vec3(0.0);
    vec3 first_dir = vec3(0.0), prev_dir = vec3(0.0), prev = vec3(0.0);
    bool have_prev = false, have_first = false;
    float prev_dot = 0.0;
    // Walk the rim, clipping each edge to the hemisphere as we go.
    for (int i = 0; i <= GP_DISK_EDGES; ++i) {
        float phi = 2.0 * gp_PI * float(i % GP_DISK_EDGES) / float(GP_DISK_EDGES);
        vec3 q = c + grow * (cos(phi) * u + sin(phi) * v);
        float dq = dot(n, q);
        if (i > 0) {
            vec3 a = prev, b = q;
            float da = prev_dot, db = dq;
            if ((da >= 0.0) != (db >= 0.0)) {
                vec3 x = normalize(mix(a, b, da / (da - db)));
                if (have_prev) sum += gp_edge_integral(prev_dir, x);
                else { first_dir = x; have_first = true; }
                prev_dir = x; have_prev = true;
            }
            if (db >= 0.0) {
                vec3 y = normalize(b);
                if (have_prev) sum += gp_edge_integral(prev_dir, y);
                else { first_dir = y; have_first = true; }
                prev_dir = y; have_prev = true;
            }
        } else if (dq >= 0.0) {
            first_dir = normalize(q); prev_dir = first_dir; have_prev = true; have_first = true;
        }
        prev = q; prev_dot = dq;
    }
    if (have_first) sum += gp_edge_integral(prev_dir, first_dir);
    return 0.5 * abs(dot(n, sum));
}
