"""Warp kernels of the FEM simulator (imported only when a :class:`WarpSimulator` is built).

One kernel factory per scalar type (float32 or float64). Every kernel advances a batch of B
independent rollouts of one mesh at once: states are ``(rows, B, N)`` arrays, and a launch runs
``B * threads`` threads that ``batch_thread`` splits into (member, thread), member-major. A
single rollout is the batch B = 1 (the very same threads and sums as an unbatched kernel), and
each member of a batch sums in that same order. (Member-minor order, the members of an element
on consecutive threads over ``(rows, N, B)`` states, was measured 7 % slower per member-step on
CPU at B = 8.)

A time step is two launches: ``forces`` (one thread per tetrahedron, per entry of the cable
force map and per contact pair, all scattering into the step's force array) and ``integrate``
(one thread per node: gravity, semi-implicit Euler, frame output). Its reverse is
``integrate_adjoint``, the hand-written ``elastic_adjoint`` and, where the scene has cables or
contact, Warp's generated adjoint of ``forces`` restricted to those threads. Everything else
runs once per checkpoint segment.

Kernels never loop over a variable number of terms while accumulating into a local: Warp's
generated adjoint of such loops is wrong (checked), so every sum is a scatter instead.
"""


import warp as wp

# Shape codes of contact objects; the order matches ``_warp_fem_impl.SHAPE_CODES``.
SPHERE, CYLINDER, BOX, CAPSULE, ELLIPSOID, GRID = 0, 1, 2, 3, 4, 5

_CACHE: dict = {}


def kernels(scalar):
    """The kernel set for `scalar` (``wp.float32`` or ``wp.float64``), built once."""
    if scalar not in _CACHE:
        _CACHE[scalar] = _build(scalar)
    return _CACHE[scalar]


def _build(scalar):  # noqa: C901 - one closure per scalar type keeps the kernels in one module
    name = "cablegrad_warp_fem_" + ("f64" if scalar is wp.float64 else "f32")
    vec3 = wp.types.vector(3, scalar)
    vec4 = wp.types.vector(4, scalar)
    mat33 = wp.types.matrix((3, 3), scalar)

    @wp.func
    def batch_thread(tid: int, per_member: int):
        # (member, thread of the member) of thread `tid` of a launch over B * per_member threads.
        # The division is skipped for member 0 (all of B = 1): on CPU, unravelling a 2-d launch
        # index (an integer division per thread) made a forward step of the short trunk ~9 %
        # slower.
        member = int(0)  # noqa: UP018 - a Warp variable the branch may reassign
        i = tid
        if tid >= per_member:
            member = tid // per_member
            i = tid - member * per_member
        return member, i

    @wp.func
    def elastic_tet(e: int, x: wp.array3d(dtype=vec3), v: wp.array3d(dtype=vec3), j: int,
                    member: int, tets: wp.array(dtype=wp.vec4i), dm_inv: wp.array(dtype=mat33),
                    volume: wp.array(dtype=scalar), mu: scalar, lam: scalar, alpha: scalar,
                    k_d: scalar, k_v: scalar, f: wp.array3d(dtype=vec3)):
        # Rest-stable Neo-Hookean with damping on one tetrahedron (docs/physics.md). k_v is the
        # factor of warp.sim's volumetric damping (k_d under damping_model "warp.sim", else 0).
        t = tets[e]
        x0 = x[j, member, t[0]]
        v0 = v[j, member, t[0]]
        d1 = x[j, member, t[1]] - x0
        d2 = x[j, member, t[2]] - x0
        d3 = x[j, member, t[3]] - x0
        w1 = v[j, member, t[1]] - v0
        w2 = v[j, member, t[2]] - v0
        w3 = v[j, member, t[3]] - v0
        B = dm_inv[e]
        # Columns of F = Ds Dm^-1 and dF = dDs Dm^-1.
        F0 = d1 * B[0, 0] + d2 * B[1, 0] + d3 * B[2, 0]
        F1 = d1 * B[0, 1] + d2 * B[1, 1] + d3 * B[2, 1]
        F2 = d1 * B[0, 2] + d2 * B[1, 2] + d3 * B[2, 2]
        G0 = w1 * B[0, 0] + w2 * B[1, 0] + w3 * B[2, 0]
        G1 = w1 * B[0, 1] + w2 * B[1, 1] + w3 * B[2, 1]
        G2 = w1 * B[0, 2] + w2 * B[1, 2] + w3 * B[2, 2]
        ic = wp.dot(F0, F0) + wp.dot(F1, F1) + wp.dot(F2, F2)
        c0 = wp.cross(F1, F2)
        c1 = wp.cross(F2, F0)
        c2 = wp.cross(F0, F1)
        J = wp.dot(F0, c0)
        a = mu * (scalar(1.0) - scalar(1.0) / (ic + scalar(1.0)))
        b = lam * (J - alpha)
        if k_v != scalar(0.0):
            # warp.sim's D = sum_{i=1..3} dJ/dx_i . v_i from absolute velocities (node 0's term
            # left out, as warp.sim and Newton do): D = sum_k c_k . U_k, U = [v1 v2 v3] Dm^-1.
            v1 = v[j, member, t[1]]
            v2 = v[j, member, t[2]]
            v3 = v[j, member, t[3]]
            U0 = v1 * B[0, 0] + v2 * B[1, 0] + v3 * B[2, 0]
            U1 = v1 * B[0, 1] + v2 * B[1, 1] + v3 * B[2, 1]
            U2 = v1 * B[0, 2] + v2 * B[1, 2] + v3 * B[2, 2]
            b = b + k_v * (wp.dot(c0, U0) + wp.dot(c1, U1) + wp.dot(c2, U2))
        P0 = a * F0 + b * c0 + k_d * G0
        P1 = a * F1 + b * c1 + k_d * G1
        P2 = a * F2 + b * c2 + k_d * G2
        # H = -V P Dm^-T; column i of H is the force on node i + 1.
        nv = -volume[e]
        f1 = nv * (P0 * B[0, 0] + P1 * B[0, 1] + P2 * B[0, 2])
        f2 = nv * (P0 * B[1, 0] + P1 * B[1, 1] + P2 * B[1, 2])
        f3 = nv * (P0 * B[2, 0] + P1 * B[2, 1] + P2 * B[2, 2])
        wp.atomic_add(f, j, member, t[0], -(f1 + f2 + f3))
        wp.atomic_add(f, j, member, t[1], f1)
        wp.atomic_add(f, j, member, t[2], f2)
        wp.atomic_add(f, j, member, t[3], f3)

    @wp.func
    def via_point(k: int, y: wp.array3d(dtype=vec3), j: int, member: int,
                  via_nodes: wp.array(dtype=wp.vec4i), via_w: wp.array(dtype=vec4)):
        n = via_nodes[k]
        w = via_w[k]
        return w[0] * y[j, member, n[0]] + w[1] * y[j, member, n[1]] + \
            w[2] * y[j, member, n[2]] + w[3] * y[j, member, n[3]]

    @wp.func
    def pull_ratio(c: int, t: scalar, p: wp.array3d(dtype=scalar), member: int, num_keys: int,
                   key_rate: scalar):
        r = p[member, 0, c]
        if num_keys > 1:
            s = t * key_rate
            k0 = wp.min(wp.max(int(wp.floor(s)), 0), num_keys - 2)
            u = s - scalar(k0)
            r = (scalar(1.0) - u) * p[member, k0, c] + u * p[member, k0 + 1, c]
        return r

    @wp.func
    def via_force(k: int, x: wp.array3d(dtype=vec3), v: wp.array3d(dtype=vec3), j: int,
                  member: int, t: scalar, via_nodes: wp.array(dtype=wp.vec4i),
                  via_w: wp.array(dtype=vec4), via_cable: wp.array(dtype=int),
                  via_end: wp.array(dtype=wp.vec2i), cable_k: wp.array(dtype=scalar),
                  cable_b: wp.array(dtype=scalar), p: wp.array3d(dtype=scalar), num_keys: int,
                  key_rate: scalar):
        c = via_cable[k]
        h = via_point(k, x, j, member, via_nodes, via_w)
        f = -cable_b[c] * via_point(k, v, j, member, via_nodes, via_w)
        pk = pull_ratio(c, t, p, member, num_keys, key_rate) * cable_k[c]
        ends = via_end[k]
        if ends[0] == 0:  # interval (k - 1, k): this via point is its end b
            f = f - pk * (h - via_point(k - 1, x, j, member, via_nodes, via_w))
        if ends[1] == 0:  # interval (k, k + 1): this via point is its end a
            f = f + pk * (via_point(k + 1, x, j, member, via_nodes, via_w) - h)
        return f

    @wp.func
    def sdf_primitive(kind: int, q: vec3, size: vec3):
        # Signed distance and its gradient in the object's local frame (cablegrad.Shape.sdf).
        zero = scalar(0.0)
        phi = zero
        g = vec3(zero, zero, zero)
        if kind == SPHERE:
            r = wp.length(q)
            phi = r - size[0]
            if r > zero:
                g = q / r
            else:
                g = vec3(zero, zero, scalar(1.0))
        elif kind == CYLINDER or kind == BOX:
            d = vec3(wp.abs(q[0]) - size[0] * scalar(0.5), wp.abs(q[1]) - size[1] * scalar(0.5),
                     wp.abs(q[2]) - size[2] * scalar(0.5))
            s = vec3(wp.sign(q[0]), wp.sign(q[1]), wp.sign(q[2]))
            rho = zero
            rdir = vec3(zero, zero, zero)
            if kind == CYLINDER:
                rho = wp.sqrt(q[0] * q[0] + q[1] * q[1])
                if rho > zero:
                    rdir = vec3(q[0] / rho, q[1] / rho, zero)
                else:
                    rdir = vec3(scalar(1.0), zero, zero)
                d = vec3(rho - size[0], wp.abs(q[2]) - size[1] * scalar(0.5), -scalar(1.0e30))
            m = wp.max(d[0], wp.max(d[1], d[2]))
            if m <= zero:
                phi = m
                if kind == CYLINDER:
                    if d[0] >= d[1]:
                        g = rdir
                    else:
                        g = vec3(zero, zero, s[2])
                else:
                    if d[0] >= d[1] and d[0] >= d[2]:
                        g = vec3(s[0], zero, zero)
                    elif d[1] >= d[2]:
                        g = vec3(zero, s[1], zero)
                    else:
                        g = vec3(zero, zero, s[2])
            else:
                e0 = wp.max(d[0], zero)
                e1 = wp.max(d[1], zero)
                e2 = wp.max(d[2], zero)
                phi = wp.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
                if kind == CYLINDER:
                    g = (e0 * rdir + vec3(zero, zero, e1 * s[2])) / phi
                else:
                    g = vec3(e0 * s[0], e1 * s[1], e2 * s[2]) / phi
        elif kind == CAPSULE:
            hl = size[1] * scalar(0.5)
            z = wp.clamp(q[2], -hl, hl)
            dq = vec3(q[0], q[1], q[2] - z)
            r = wp.length(dq)
            phi = r - size[0]
            if r > zero:
                g = dq / r
            else:
                g = vec3(scalar(1.0), zero, zero)
        elif kind == ELLIPSOID:
            a = vec3(q[0] / size[0], q[1] / size[1], q[2] / size[2])
            b = vec3(a[0] / size[0], a[1] / size[1], a[2] / size[2])
            k0 = wp.length(a)
            k1 = wp.length(b)
            if k1 > zero:
                phi = k0 * (k0 - scalar(1.0)) / k1
                dk0 = vec3(b[0], b[1], b[2]) / k0
                dk1 = vec3(b[0] / (size[0] * size[0]), b[1] / (size[1] * size[1]),
                           b[2] / (size[2] * size[2])) / k1
                g = ((scalar(2.0) * k0 - scalar(1.0)) * k1 * dk0 - k0 * (k0 - scalar(1.0)) * dk1) \
                    / (k1 * k1)
            else:
                phi = -wp.min(size[0], wp.min(size[1], size[2]))
                g = vec3(zero, zero, scalar(1.0))
        return phi, g

    @wp.func
    def sdf_grid(q: vec3, origin: vec3, spacing: scalar, info: wp.vec4i,
                 values: wp.array(dtype=scalar)):
        # Trilinear interpolation; the gradient is the interpolant's exact derivative. Outside
        # the grid the point is reported as far outside (no contact).
        u = (q - origin) / spacing
        nx = info[1]
        ny = info[2]
        nz = info[3]
        phi = scalar(1.0e30)
        g = vec3(scalar(0.0), scalar(0.0), scalar(1.0))
        inside = u[0] >= scalar(0.0) and u[1] >= scalar(0.0) and u[2] >= scalar(0.0)
        inside = inside and u[0] <= scalar(nx - 1) and u[1] <= scalar(ny - 1)
        inside = inside and u[2] <= scalar(nz - 1)
        if inside:
            i = wp.min(int(u[0]), nx - 2)
            k = wp.min(int(u[1]), ny - 2)
            m = wp.min(int(u[2]), nz - 2)
            fx = u[0] - scalar(i)
            fy = u[1] - scalar(k)
            fz = u[2] - scalar(m)
            base = info[0] + (i * ny + k) * nz + m
            sx = ny * nz
            c000 = values[base]
            c001 = values[base + 1]
            c010 = values[base + nz]
            c011 = values[base + nz + 1]
            c100 = values[base + sx]
            c101 = values[base + sx + 1]
            c110 = values[base + sx + nz]
            c111 = values[base + sx + nz + 1]
            one = scalar(1.0)
            c00 = c000 * (one - fz) + c001 * fz
            c01 = c010 * (one - fz) + c011 * fz
            c10 = c100 * (one - fz) + c101 * fz
            c11 = c110 * (one - fz) + c111 * fz
            c0 = c00 * (one - fy) + c01 * fy
            c1 = c10 * (one - fy) + c11 * fy
            phi = c0 * (one - fx) + c1 * fx
            gx = c1 - c0
            gy = (c01 - c00) * (one - fx) + (c11 - c10) * fx
            gz = ((c001 - c000) * (one - fy) + (c011 - c010) * fy) * (one - fx) + \
                ((c101 - c100) * (one - fy) + (c111 - c110) * fy) * fx
            g = vec3(gx, gy, gz) / spacing
        return phi, g

    @wp.func
    def contact_force(xi: vec3, vi: vec3, o: int, c_kind: wp.array(dtype=int),
                      c_center: wp.array(dtype=vec3), c_rot: wp.array(dtype=mat33),
                      c_size: wp.array(dtype=vec3), c_par: wp.array2d(dtype=scalar),
                      c_grid: wp.array(dtype=wp.vec4i), grid_values: wp.array(dtype=scalar)):
        # Penalty contact of one node with object o (docs/physics.md, "Contact").
        zero = scalar(0.0)
        f = vec3(zero, zero, zero)
        R = c_rot[o]
        q = wp.transpose(R) @ (xi - c_center[o])
        kind = c_kind[o]
        phi = zero
        gl = vec3(zero, zero, zero)
        if kind == GRID:
            phi, gl = sdf_grid(q, c_size[o], c_par[o, 5], c_grid[o], grid_values)
        else:
            phi, gl = sdf_primitive(kind, q, c_size[o])
        phi = phi - c_par[o, 4]
        g = R @ gl
        gn = wp.length(g)
        if phi < zero and gn > zero:
            n = g / gn
            vn = wp.dot(vi, n)
            vt = vi - vn * n
            fn = c_par[o, 0] * (-phi) - c_par[o, 1] * wp.min(vn, zero)
            vt2 = wp.dot(vt, vt)
            fv = c_par[o, 3]
            denom = fv
            if vt2 > fv * fv:
                denom = wp.sqrt(vt2)
            f = fn * n - (c_par[o, 2] * fn / denom) * vt
        return f

    @wp.kernel(module=name)
    def forces(x: wp.array3d(dtype=vec3), v: wp.array3d(dtype=vec3), row: int, j: int,
               segment: wp.array(dtype=int), segment_steps: int, dt: scalar,
               num_tets: int, tets: wp.array(dtype=wp.vec4i), dm_inv: wp.array(dtype=mat33),
               volume: wp.array(dtype=scalar), mu: scalar, lam: scalar, alpha: scalar,
               k_d: scalar, k_v: scalar,
               num_map: int, map_node: wp.array(dtype=int), map_via: wp.array(dtype=int),
               map_w: wp.array(dtype=scalar), via_nodes: wp.array(dtype=wp.vec4i),
               via_w: wp.array(dtype=vec4), via_cable: wp.array(dtype=int),
               via_end: wp.array(dtype=wp.vec2i), cable_k: wp.array(dtype=scalar),
               cable_b: wp.array(dtype=scalar), p: wp.array3d(dtype=scalar), num_keys: int,
               key_rate: scalar,
               num_pairs: int, inv_mass: wp.array(dtype=scalar), c_kind: wp.array(dtype=int),
               c_center: wp.array(dtype=vec3), c_rot: wp.array(dtype=mat33),
               c_size: wp.array(dtype=vec3), c_par: wp.array2d(dtype=scalar),
               c_grid: wp.array(dtype=wp.vec4i), grid_values: wp.array(dtype=scalar),
               f: wp.array3d(dtype=vec3)):
        # One launch for every force of step j of every batch member (state in row `row` of x,
        # v, f; B * (num_tets + num_map + num_pairs) threads): per member, threads [0, num_tets)
        # are tetrahedra, the next num_map threads are entries of the cable force map M, the
        # last num_pairs threads are (contact object, node) pairs. Each scatters into
        # f[row, member]; no thread loops, so Warp's generated adjoint (used for cables and
        # contact) is exact.
        member, tid = batch_thread(wp.tid(), num_tets + num_map + num_pairs)
        if tid < num_tets:
            elastic_tet(tid, x, v, row, member, tets, dm_inv, volume, mu, lam, alpha, k_d, k_v,
                        f)
        elif tid < num_tets + num_map:
            e = tid - num_tets
            t = scalar(segment[0] * segment_steps + j) * dt
            fk = via_force(map_via[e], x, v, row, member, t, via_nodes, via_w, via_cable,
                           via_end, cable_k, cable_b, p, num_keys, key_rate)
            wp.atomic_add(f, row, member, map_node[e], map_w[e] * fk)
        elif tid < num_tets + num_map + num_pairs:
            q = tid - num_tets - num_map
            n_nodes = x.shape[2]
            i = q % n_nodes
            if inv_mass[i] > scalar(0.0):
                fc = contact_force(x[row, member, i], v[row, member, i], q // n_nodes, c_kind,
                                   c_center, c_rot, c_size, c_par, c_grid, grid_values)
                wp.atomic_add(f, row, member, i, fc)

    @wp.kernel(module=name)
    def integrate(x: wp.array3d(dtype=vec3), v: wp.array3d(dtype=vec3),
                  f: wp.array3d(dtype=vec3), j: int, segment: wp.array(dtype=int),
                  segment_steps: int, dt: scalar, decay: scalar, inv_mass: wp.array(dtype=scalar),
                  gravity: vec3, frame_at: wp.array(dtype=int), frames: wp.array3d(dtype=vec3)):
        # Semi-implicit Euler; fixed nodes (zero inverse mass) keep x and v = 0 exactly. `decay`
        # = 1 / (1 + alpha dt) applies the mass-proportional damping -alpha m v implicitly.
        member, i = batch_thread(wp.tid(), x.shape[2])
        w = inv_mass[i]
        x_new = x[j, member, i]
        v_new = vec3(scalar(0.0), scalar(0.0), scalar(0.0))
        if w > scalar(0.0):
            v_new = decay * (v[j, member, i] + dt * (w * f[j, member, i] + gravity))
            x_new = x_new + dt * v_new
        x[j + 1, member, i] = x_new
        v[j + 1, member, i] = v_new
        fr = frame_at[segment[0] * segment_steps + j + 1]
        if fr >= 0:
            frames[member, fr, i] = x_new

    @wp.kernel(module=name)
    def integrate_adjoint(j: int, segment: wp.array(dtype=int), segment_steps: int, dt: scalar,
                          decay: scalar, inv_mass: wp.array(dtype=scalar),
                          frame_at: wp.array(dtype=int),
                          d_frames: wp.array3d(dtype=vec3), adj_x: wp.array2d(dtype=vec3),
                          adj_v: wp.array2d(dtype=vec3), adj_f: wp.array2d(dtype=vec3)):
        # Reverse of `integrate` at step j: on entry adj_x, adj_v hold dl/dx_{j+1}, dl/dv_{j+1};
        # on exit the part of dl/dx_j, dl/dv_j that bypasses the forces, and adj_f = dl/df_j.
        member, i = batch_thread(wp.tid(), adj_x.shape[1])
        ax = adj_x[member, i]
        fr = frame_at[segment[0] * segment_steps + j + 1]
        if fr >= 0:
            ax = ax + d_frames[member, fr, i]
        w = inv_mass[i]
        av = vec3(scalar(0.0), scalar(0.0), scalar(0.0))
        af = vec3(scalar(0.0), scalar(0.0), scalar(0.0))
        if w > scalar(0.0):
            av = decay * (adj_v[member, i] + dt * ax)
            af = (dt * w) * av
        adj_x[member, i] = ax
        adj_v[member, i] = av
        adj_f[member, i] = af

    @wp.kernel(module=name)
    def elastic_adjoint(x: wp.array3d(dtype=vec3), v: wp.array3d(dtype=vec3), j: int,
                        tets: wp.array(dtype=wp.vec4i), dm_inv: wp.array(dtype=mat33),
                        volume: wp.array(dtype=scalar), mu: scalar, lam: scalar, alpha: scalar,
                        k_d: scalar, k_v: scalar, adj_f: wp.array2d(dtype=vec3),
                        adj_x: wp.array2d(dtype=vec3), adj_v: wp.array2d(dtype=vec3)):
        # Hand-written reverse of `elastic_tet` (about the cost of the forward, where Warp's
        # generated adjoint costs several times it): adj_x, adj_v += (df/dx)^T adj_f, ...
        member, e = batch_thread(wp.tid(), tets.shape[0])
        t = tets[e]
        x0 = x[j, member, t[0]]
        d1 = x[j, member, t[1]] - x0
        d2 = x[j, member, t[2]] - x0
        d3 = x[j, member, t[3]] - x0
        B = dm_inv[e]
        F0 = d1 * B[0, 0] + d2 * B[1, 0] + d3 * B[2, 0]
        F1 = d1 * B[0, 1] + d2 * B[1, 1] + d3 * B[2, 1]
        F2 = d1 * B[0, 2] + d2 * B[1, 2] + d3 * B[2, 2]
        ic = wp.dot(F0, F0) + wp.dot(F1, F1) + wp.dot(F2, F2)
        c0 = wp.cross(F1, F2)
        c1 = wp.cross(F2, F0)
        c2 = wp.cross(F0, F1)
        J = wp.dot(F0, c0)
        s = scalar(1.0) / (ic + scalar(1.0))
        a = mu * (scalar(1.0) - s)
        b = lam * (J - alpha)
        zero = vec3(scalar(0.0), scalar(0.0), scalar(0.0))
        U0 = zero
        U1 = zero
        U2 = zero
        if k_v != scalar(0.0):
            v1 = v[j, member, t[1]]
            v2 = v[j, member, t[2]]
            v3 = v[j, member, t[3]]
            U0 = v1 * B[0, 0] + v2 * B[1, 0] + v3 * B[2, 0]
            U1 = v1 * B[0, 1] + v2 * B[1, 1] + v3 * B[2, 1]
            U2 = v1 * B[0, 2] + v2 * B[1, 2] + v3 * B[2, 2]
            b = b + k_v * (wp.dot(c0, U0) + wp.dot(c1, U1) + wp.dot(c2, U2))
        g0 = adj_f[member, t[0]]
        a0 = adj_f[member, t[1]] - g0
        a1 = adj_f[member, t[2]] - g0
        a2 = adj_f[member, t[3]] - g0
        nv = -volume[e]
        # dl/dP, column k: nv * sum_i a_i B[i, k]
        Q0 = nv * (a0 * B[0, 0] + a1 * B[1, 0] + a2 * B[2, 0])
        Q1 = nv * (a0 * B[0, 1] + a1 * B[1, 1] + a2 * B[2, 1])
        Q2 = nv * (a0 * B[0, 2] + a1 * B[1, 2] + a2 * B[2, 2])
        adj_ic = (wp.dot(Q0, F0) + wp.dot(Q1, F1) + wp.dot(Q2, F2)) * mu * s * s
        qc = wp.dot(Q0, c0) + wp.dot(Q1, c1) + wp.dot(Q2, c2)
        adj_J = lam * qc
        # dl/dc_k = b Q_k (+ dl/dD U_k with the volumetric damping D = sum_k c_k . U_k)
        adj_D = k_v * qc
        y0 = b * Q0
        y1 = b * Q1
        y2 = b * Q2
        if k_v != scalar(0.0):
            y0 = y0 + adj_D * U0
            y1 = y1 + adj_D * U1
            y2 = y2 + adj_D * U2
        two = scalar(2.0) * adj_ic
        A0 = a * Q0 + two * F0 + adj_J * c0 + wp.cross(y1, F2) + wp.cross(F1, y2)
        A1 = a * Q1 + two * F1 + adj_J * c1 + wp.cross(F2, y0) + wp.cross(y2, F0)
        A2 = a * Q2 + two * F2 + adj_J * c2 + wp.cross(y0, F1) + wp.cross(F0, y1)
        # back to node positions: d_m = x_m - x_0 with F_k = sum_m d_m B[m-1, k]
        e1 = A0 * B[0, 0] + A1 * B[0, 1] + A2 * B[0, 2]
        e2 = A0 * B[1, 0] + A1 * B[1, 1] + A2 * B[1, 2]
        e3 = A0 * B[2, 0] + A1 * B[2, 1] + A2 * B[2, 2]
        wp.atomic_add(adj_x, member, t[0], -(e1 + e2 + e3))
        wp.atomic_add(adj_x, member, t[1], e1)
        wp.atomic_add(adj_x, member, t[2], e2)
        wp.atomic_add(adj_x, member, t[3], e3)
        # damping: dF = dDs B, P += k_d dF
        h1 = k_d * (Q0 * B[0, 0] + Q1 * B[0, 1] + Q2 * B[0, 2])
        h2 = k_d * (Q0 * B[1, 0] + Q1 * B[1, 1] + Q2 * B[1, 2])
        h3 = k_d * (Q0 * B[2, 0] + Q1 * B[2, 1] + Q2 * B[2, 2])
        wp.atomic_add(adj_v, member, t[0], -(h1 + h2 + h3))
        wp.atomic_add(adj_v, member, t[1], h1)
        wp.atomic_add(adj_v, member, t[2], h2)
        wp.atomic_add(adj_v, member, t[3], h3)
        if k_v != scalar(0.0):
            # dD/dv_i = dJ/dx_i = sum_k c_k B[i-1, k] for i = 1..3; node 0 is not in D.
            wp.atomic_add(adj_v, member, t[1], adj_D * (c0 * B[0, 0] + c1 * B[0, 1] + c2 * B[0, 2]))
            wp.atomic_add(adj_v, member, t[2], adj_D * (c0 * B[1, 0] + c1 * B[1, 1] + c2 * B[1, 2]))
            wp.atomic_add(adj_v, member, t[3], adj_D * (c0 * B[2, 0] + c1 * B[2, 1] + c2 * B[2, 2]))

    @wp.kernel(module=name)
    def load_state(bx: wp.array3d(dtype=vec3), bv: wp.array3d(dtype=vec3),
                   segment: wp.array(dtype=int), x: wp.array3d(dtype=vec3),
                   v: wp.array3d(dtype=vec3)):
        member, i = batch_thread(wp.tid(), x.shape[2])
        b = segment[0]
        x[0, member, i] = bx[b, member, i]
        v[0, member, i] = bv[b, member, i]

    @wp.kernel(module=name)
    def store_state(x: wp.array3d(dtype=vec3), v: wp.array3d(dtype=vec3), last: int,
                    segment: wp.array(dtype=int), bx: wp.array3d(dtype=vec3),
                    bv: wp.array3d(dtype=vec3), speed2: wp.array2d(dtype=scalar),
                    bad: wp.array2d(dtype=int)):
        # Saves the segment's end state and the stability guard's numbers (per batch member)
        # for this boundary.
        member, i = batch_thread(wp.tid(), x.shape[2])
        b = segment[0] + 1
        xi = x[last, member, i]
        vi = v[last, member, i]
        bx[b, member, i] = xi
        bv[b, member, i] = vi
        s2 = wp.dot(vi, vi)
        if wp.isfinite(s2 + wp.dot(xi, xi)):
            wp.atomic_max(speed2, b, member, s2)
        else:
            bad[b, member] = 1

    @wp.kernel(module=name)
    def shift_segment(segment: wp.array(dtype=int), by: int):
        segment[0] = segment[0] + by

    return dict(vec3=vec3, vec4=vec4, mat33=mat33, forces=forces,
                integrate=integrate, integrate_adjoint=integrate_adjoint,
                elastic_adjoint=elastic_adjoint, load_state=load_state, store_state=store_state,
                shift_segment=shift_segment)
