"""The rig frozen at one instant, and backward ray tracing through it.

``trace(scene, o, d)`` follows rays from the camera: load-frame posts and background in air,
the outer cell wall (stickers on it are opaque), air → acrylic → water by vector Snell's law,
the specimen assembly (membrane, pedestal, cap, ram: an implicit surface, found by sphere
tracing then Newton polishing along the ray), or on through the far wall (where the stickers
show their backs) into air again. Each ray ends on a *kind* of surface with the coordinates
its texture needs; ``shade`` turns those into reflectance. Lengths mm.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recon.targets import TargetLayout
from tests.fakes.cell import CellGeometry, intersect_quadric, quadric_normal, refract
from tests.fakes.specimen import SpecimenGeometry
from tests.fakes.textures import PAPER, CharucoTexture, MarkerTable
from tests.fakes.frames import rows_times

# surface kinds
BACKDROP, PLATE, TIR, STICKER_FRONT, STICKER_BACK, MEMBRANE, PEDESTAL, CAP, RAM = range(9)
POST0 = 10          # + 4·post + face
LATEX = 0.74
METAL = 0.50
RAM_GREY = 0.30
POST_GREY = 0.16
PLATE_GREY = 0.12
BACK_OF_LABEL = 0.82
TIR_GREY = 0.70
TWO_PI = 2 * np.pi


def wrap_pi(x):
    return (x + np.pi) % TWO_PI - np.pi


@dataclass
class Scene:
    cell: CellGeometry
    spec: SpecimenGeometry
    layout: TargetLayout
    cell_mid_z: float             # global height of the cell frame's origin (nominal)

    def __post_init__(self) -> None:
        L = self.layout
        d = L.dictionary
        self.stickers = MarkerTable(d, L.cell.ids, quiet=1, label=PAPER, background=PAPER)
        self.rings = MarkerTable(d, list(L.pedestal.ids) + list(L.cap.ids), quiet=1, label=PAPER,
                                 background=METAL)
        self.posts = MarkerTable(d, L.ids_by_group()["control"], quiet=2, label=PAPER,
                                 background=POST_GREY)
        if L.membrane_style == "aruco":
            self.membrane_table = MarkerTable(d, L.membrane_aruco.ids, quiet=0, label=LATEX,
                                              background=LATEX, white=LATEX)
        else:
            cs = L.membrane_charuco
            self.charuco = CharucoTexture(cs.squares_x, cs.squares_y, cs.square_mm, cs.marker_mm,
                                          d, cs.first_id, outside=LATEX, wrap_x=True)
        self._sticker_setup()
        self.r_ref = self.spec.R0 + self.spec.t0

    # ---- sticker lookup: rings (nearest ring, nearest column) and strips -----------------
    def _sticker_setup(self) -> None:
        cs = self.layout.cell
        pos = cs.positions()
        self.sticker_half = 0.5 * self.stickers.n_label / self.stickers.n_marker * cs.marker_mm
        self.ring_z = np.array(cs.ring_z_mm) - self.cell_mid_z
        nr = len(cs.ring_z_mm) * cs.per_ring
        self.ring_rows = np.array([self.stickers.index[p[0]] for p in pos[:nr]]).reshape(
            len(cs.ring_z_mm), cs.per_ring) if nr else np.zeros((0, 0), int)
        self.strip_z = np.linspace(cs.strip_z_mm[0], cs.strip_z_mm[1], cs.per_strip) - self.cell_mid_z
        self.strip_rows = np.full((max(cs.strips, 1), cs.per_strip), -1)
        by_place = {(round(t, 6), round(z, 6)): i for i, t, z in pos[nr:]}
        for s in range(cs.strips):
            theta = cs.theta0_deg + 180.0 / cs.per_ring + 360.0 * s / cs.strips
            for r, z in enumerate(np.linspace(cs.strip_z_mm[0], cs.strip_z_mm[1], cs.per_strip)):
                i = by_place.get((round(theta, 6), round(float(z), 6)))
                if i is not None:
                    self.strip_rows[s, r] = self.stickers.index[i]

    def sticker_at(self, p_local):
        """(row in the sticker table or −1, a right, b down) for points on the outer wall."""
        cs = self.layout.cell
        R = np.sqrt(self.cell.outer.C)
        theta = np.arctan2(p_local[:, 1], p_local[:, 0])
        z = p_local[:, 2]
        row = np.full(len(z), -1)
        a = np.zeros(len(z))
        b = np.zeros(len(z))
        h = self.sticker_half
        if len(self.ring_z):
            ri = np.argmin(np.abs(z[:, None] - self.ring_z[None, :]), axis=1)
            step = TWO_PI / cs.per_ring
            ci = np.round((theta - np.deg2rad(cs.theta0_deg)) / step).astype(int) % cs.per_ring
            aa = wrap_pi(theta - np.deg2rad(cs.theta0_deg) - ci * step) * R
            bb = -(z - self.ring_z[ri])
            inside = (np.abs(aa) < h) & (np.abs(bb) < h)
            row = np.where(inside, self.ring_rows[ri, ci], row)
            a = np.where(inside, aa, a)
            b = np.where(inside, bb, b)
        if cs.strips and cs.per_strip:
            step = TWO_PI / cs.strips
            th0 = np.deg2rad(cs.theta0_deg + 180.0 / cs.per_ring)
            si = np.round((theta - th0) / step).astype(int) % cs.strips
            aa = wrap_pi(theta - th0 - si * step) * R
            dz = (cs.strip_z_mm[1] - cs.strip_z_mm[0]) / max(cs.per_strip - 1, 1)
            zi = np.clip(np.round((z - self.strip_z[0]) / dz).astype(int), 0, cs.per_strip - 1)
            bb = -(z - self.strip_z[zi])
            cand = self.strip_rows[si, zi]
            inside = (cand >= 0) & (np.abs(aa) < h) & (np.abs(bb) < h)
            row = np.where(inside, cand, row)
            a = np.where(inside, aa, a)
            b = np.where(inside, bb, b)
        return row, a, b

    # ---- load-frame posts ------------------------------------------------------------------
    def intersect_posts(self, o, d):
        """Nearest post face hit: (t or inf, kind, table row, a, b)."""
        n = len(o)
        best_t = np.full(n, np.inf)
        kind = np.zeros(n, np.int64)
        row = np.full(n, -1)
        a = np.zeros(n)
        b = np.zeros(n)
        dxy = np.hypot(d[:, 0], d[:, 1])
        for p_i, post in enumerate(self.layout.control):
            hw = post.width_mm / 2
            # cull: rays whose horizontal line passes the post axis farther than its half-diagonal
            rx, ry = post.centre_mm[0] - o[:, 0], post.centre_mm[1] - o[:, 1]
            near = np.abs(rx * d[:, 1] - ry * d[:, 0]) <= (hw * 1.4143 + 1e-6) * dxy
            sel = np.flatnonzero(near)
            if sel.size == 0:
                continue
            rot = np.deg2rad(post.rotation_deg)
            c, s = np.cos(rot), np.sin(rot)
            os_, ds_ = o[sel], d[sel]
            ox = (os_[:, 0] - post.centre_mm[0]) * c + (os_[:, 1] - post.centre_mm[1]) * s
            oy = -(os_[:, 0] - post.centre_mm[0]) * s + (os_[:, 1] - post.centre_mm[1]) * c
            dx = ds_[:, 0] * c + ds_[:, 1] * s
            dy = -ds_[:, 0] * s + ds_[:, 1] * c
            with np.errstate(divide="ignore", invalid="ignore"):
                tx1, tx2 = (-hw - ox) / dx, (hw - ox) / dx
                ty1, ty2 = (-hw - oy) / dy, (hw - oy) / dy
            txn, txf = np.minimum(tx1, tx2), np.maximum(tx1, tx2)
            tyn, tyf = np.minimum(ty1, ty2), np.maximum(ty1, ty2)
            t_enter = np.maximum(txn, tyn)
            t_exit = np.minimum(txf, tyf)
            hit = (t_enter <= t_exit) & (t_enter > 1e-6) & (t_enter < best_t[sel])
            if not hit.any():
                continue
            sel, t_enter, dx, dy, ox, oy, txn, tyn = (x[hit] for x in (sel, t_enter, dx, dy, ox, oy, txn, tyn))
            x_face = txn >= tyn
            sx = np.sign(np.where(x_face, -dx, -dy))     # which side of the slab was entered
            face = np.where(x_face, np.where(sx > 0, 0, 2), np.where(sx > 0, 1, 3))
            pz = o[sel, 2] + t_enter * d[sel, 2]
            lx, ly = ox + t_enter * dx, oy + t_enter * dy
            # viewer's right on face f (normal at rot + 90f): (−sin, cos) of that angle
            right = np.select([face == 0, face == 1, face == 2], [ly, -lx, -ly], lx)
            zs = np.array(post.z_mm)
            zi = np.argmin(np.abs(pz[:, None] - zs[None, :]), axis=1)
            ids = face * len(zs) + zi
            rows = np.array([self.posts.index[i] for i in post.ids])
            best_t[sel] = t_enter
            kind[sel] = POST0 + 4 * p_i + face
            row[sel] = rows[ids]
            a[sel] = right
            b[sel] = -(pz - zs[zi])
        return best_t, kind, row, a, b

    # ---- specimen ---------------------------------------------------------------------------
    def _bound_cylinder(self, o, d):
        """Ray parameters where a ray (specimen frame) is inside the bounding cylinder."""
        Rb = self.spec.bounding_radius
        A = d[:, 0] ** 2 + d[:, 1] ** 2
        B = 2 * (o[:, 0] * d[:, 0] + o[:, 1] * d[:, 1])
        C = o[:, 0] ** 2 + o[:, 1] ** 2 - Rb * Rb
        disc = B * B - 4 * A * C
        ok = (disc > 0) & (A > 1e-12)
        sq = np.sqrt(np.where(ok, disc, 0))
        with np.errstate(divide="ignore", invalid="ignore"):
            t0 = (-B - sq) / (2 * A)
            t1 = (-B + sq) / (2 * A)
        return ok, t0, t1

    def trace_specimen(self, o, d, t_max):
        """First hit of rays (specimen frame) on the assembly within [0, t_max].

        Sphere tracing (steps F/L, safe for a Lipschitz bound L) accelerated by secant steps,
        then, once the root is bracketed, Illinois false position to |F| < 1e-8 mm.
        Returns (hit mask, t, hit indices, part, pre-shear points)."""
        sp = self.spec
        n = len(o)
        ok, t0, t1 = self._bound_cylinder(o, d)
        t_all = np.maximum(np.where(ok, t0, 0.0), 0.0)
        t_end_all = np.minimum(np.where(ok, t1, 0.0), t_max)
        idx = np.flatnonzero(ok & (t_all < t_end_all))
        hit = np.zeros(n, bool)
        L = sp.lipschitz
        oo, dd, t, t_end = o[idx], d[idx], t_all[idx], t_end_all[idx]
        f = sp.implicit(oo + t[:, None] * dd, want_part=False)[0]
        tp, fp = t.copy(), f.copy()          # previous point (outside, F > 0)
        lo, flo = t.copy(), f.copy()         # bracket [lo, hi] once F(hi) < 0
        hi, fhi = t.copy(), f.copy()
        side = np.zeros(len(t), np.int8)
        br = f < 0                            # started inside: treat as a hit at the start
        for _ in range(60):
            done = (np.abs(f) < 1e-8) | br & (hi - lo < 1e-9)
            gone = ~br & (t > t_end)
            if done.any() or gone.any():
                hit[idx[done]] = True
                t_all[idx[done]] = t[done]
                keep = ~(done | gone)
                idx, oo, dd, t, t_end, f, tp, fp = (x[keep] for x in (idx, oo, dd, t, t_end, f, tp, fp))
                lo, flo, hi, fhi, side, br = (x[keep] for x in (lo, flo, hi, fhi, side, br))
            if idx.size == 0:
                break
            # marching (not bracketed): safe step, stretched by a secant estimate
            safe = f / L
            with np.errstate(divide="ignore", invalid="ignore"):
                sec = np.where(fp > f * 1.0001, f * (t - tp) / (fp - f), safe)
            step = np.clip(sec, safe, 4.0 * safe + 0.05)
            # bracketed: Illinois false position
            with np.errstate(divide="ignore", invalid="ignore"):
                fl = lo - flo * (hi - lo) / (fhi - flo)
            fl = np.where(np.isfinite(fl), np.clip(fl, lo, hi), 0.5 * (lo + hi))
            t_new = np.where(br, fl, t + step)
            f_new = sp.implicit(oo + t_new[:, None] * dd, want_part=False)[0]
            # update brackets
            newly = ~br & (f_new < 0)
            lo = np.where(newly, t, lo)
            flo = np.where(newly, f, flo)
            hi = np.where(newly, t_new, hi)
            fhi = np.where(newly, f_new, fhi)
            in_br = br
            neg = in_br & (f_new < 0)
            pos = in_br & ~(f_new < 0)
            hi = np.where(neg, t_new, hi)
            fhi = np.where(neg, f_new, fhi)
            flo = np.where(neg & (side == -1), 0.5 * flo, flo)
            lo = np.where(pos, t_new, lo)
            flo = np.where(pos, f_new, flo)
            fhi = np.where(pos & (side == 1), 0.5 * fhi, fhi)
            side = np.where(neg, -1, np.where(pos, 1, side)).astype(np.int8)
            br = br | newly
            tp = np.where(br, tp, t)
            fp = np.where(br, fp, f)
            t, f = t_new, f_new
        hidx = np.flatnonzero(hit)
        p = o[hidx] + t_all[hidx, None] * d[hidx]
        _, part, p0 = sp.implicit(p)
        return hit, t_all, hidx, part, p0

    def membrane_coords(self, p0):
        """(row, a, b) texture coordinates of pre-shear membrane points."""
        sp = self.spec
        theta = np.arctan2(p0[:, 1], p0[:, 0])
        Z = p0[:, 2] * sp.H0 / sp.Hb
        L = self.layout
        if L.membrane_style == "aruco":
            g = L.membrane_aruco
            step = TWO_PI / g.columns
            th0 = np.deg2rad(g.theta0_deg)
            ci = np.round((theta - th0) / step).astype(int) % g.columns
            zr = g.ring_heights_mm()
            ri = np.argmin(np.abs(Z[:, None] - zr[None, :]), axis=1)
            rows = self.membrane_table.index
            table = np.array([rows[g.first_id + i] for i in range(g.rings * g.columns)])
            return (table[ri * g.columns + ci], wrap_pi(theta - th0 - ci * step) * self.r_ref,
                    -(Z - zr[ri]))
        cs = L.membrane_charuco
        xb = ((theta - np.deg2rad(cs.seam_deg)) % TWO_PI) * self.r_ref
        yb = (cs.z_bottom_mm + cs.height_mm) - Z
        return np.full(len(Z), -1), xb, yb

    def ring_coords(self, part, p0):
        sp = self.spec
        theta = np.arctan2(p0[:, 1], p0[:, 0])
        ring = self.layout.pedestal if part == PEDESTAL else self.layout.cap
        z_c = -ring.offset_mm if part == PEDESTAL else sp.Hb + ring.offset_mm
        radius = sp.pedestal_radius if part == PEDESTAL else sp.cap_radius
        step = TWO_PI / ring.count
        th0 = np.deg2rad(ring.theta0_deg)
        ci = np.round((theta - th0) / step).astype(int) % ring.count
        rows = np.array([self.rings.index[i] for i in ring.ids])
        return rows[ci], wrap_pi(theta - th0 - ci * step) * radius, -(p0[:, 2] - z_c)

    # ---- the whole path ---------------------------------------------------------------------
    def trace(self, o, d):
        """Rays (global, unit d) → (kind, row, a, b) per ray."""
        n = len(o)
        kind = np.full(n, BACKDROP, np.int64)
        row = np.full(n, -1)
        a = np.zeros(n)
        b = np.zeros(n)

        def air(idx, oo, dd):
            t_post, k_post, r_post, a_post, b_post = self.intersect_posts(oo, dd)
            hitp = np.isfinite(t_post)
            kind[idx] = np.where(hitp, k_post, BACKDROP)
            row[idx] = np.where(hitp, r_post, -1)
            az = np.arctan2(dd[:, 1], dd[:, 0])
            el = np.arcsin(np.clip(dd[:, 2], -1, 1))
            a[idx] = np.where(hitp, a_post, az)
            b[idx] = np.where(hitp, b_post, el)
            return t_post

        cell = self.cell
        t_post = air(np.arange(n), o, d)
        ol, dl = cell.to_local(o), cell.dir_to_local(d)
        t1 = intersect_quadric(cell.outer, ol, dl, far=False)
        enters = np.isfinite(t1) & (t1 < t_post)
        idx = np.flatnonzero(enters)
        p1 = ol[idx] + t1[idx, None] * dl[idx]
        plate = (p1[:, 2] < cell.z_min) | (p1[:, 2] > cell.z_max)
        kind[idx[plate]] = PLATE
        row[idx[plate]] = -1
        idx, p1, d1 = idx[~plate], p1[~plate], dl[idx[~plate]]
        srow, sa, sb = self.sticker_at(p1)
        front = srow >= 0
        kind[idx[front]], row[idx[front]], a[idx[front]], b[idx[front]] = (
            STICKER_FRONT, srow[front], sa[front], sb[front])
        idx, p1, d1 = idx[~front], p1[~front], d1[~front]
        n1 = quadric_normal(cell.outer, p1)
        d2, _ = refract(d1, n1, cell.n_air / cell.n_acrylic)
        t2 = intersect_quadric(cell.inner, p1, d2, far=False)
        # rays that only cut through the wall leave by the outer wall again
        through = ~np.isfinite(t2)
        self._leave_wall(idx[through], p1[through], d2[through], kind, row, a, b, air)
        idx, p1, d2, t2 = idx[~through], p1[~through], d2[~through], t2[~through]
        p2 = p1 + t2[:, None] * d2
        d3, tir = refract(d2, quadric_normal(cell.inner, p2), cell.n_acrylic / cell.n_water)
        kind[idx[tir]], row[idx[tir]] = TIR, -1
        idx, p2, d3 = idx[~tir], p2[~tir], d3[~tir]
        t3 = intersect_quadric(cell.inner, p2, d3, far=True)
        # specimen, in its own frame
        g = cell.to_global(p2)
        dg = rows_times(d3, cell.R.T)
        os_, ds_ = self.spec.to_specimen(g), self.spec.dir_to_specimen(dg)
        hit, _, hidx, part, p0 = self.trace_specimen(os_, ds_, np.nan_to_num(t3, nan=0.0))
        sel = idx[hidx]
        memb, ped, cap, ram = (part == 0), (part == 1), (part == 2), (part == 3)
        r_, a_, b_ = self.membrane_coords(p0[memb])
        kind[sel[memb]], row[sel[memb]], a[sel[memb]], b[sel[memb]] = MEMBRANE, r_, a_, b_
        for pk, msk in ((PEDESTAL, ped), (CAP, cap)):
            r_, a_, b_ = self.ring_coords(pk, p0[msk])
            kind[sel[msk]], row[sel[msk]], a[sel[msk]], b[sel[msk]] = pk, r_, a_, b_
        kind[sel[ram]], row[sel[ram]] = RAM, -1
        miss = ~hit
        idx, p2, d3, t3 = idx[miss], p2[miss], d3[miss], t3[miss]
        p3 = p2 + np.nan_to_num(t3, nan=0.0)[:, None] * d3
        plate = ~np.isfinite(t3) | (p3[:, 2] < cell.z_min) | (p3[:, 2] > cell.z_max)
        kind[idx[plate]], row[idx[plate]] = PLATE, -1
        idx, p3, d3 = idx[~plate], p3[~plate], d3[~plate]
        d4, _ = refract(d3, quadric_normal(cell.inner, p3), cell.n_water / cell.n_acrylic)
        t4 = intersect_quadric(cell.outer, p3, d4, far=True)
        p4 = p3 + t4[:, None] * d4
        self._exit_outer(idx, p4, d4, kind, row, a, b, air)
        return kind, row, a, b

    def _leave_wall(self, idx, p, d, kind, row, a, b, air):
        t = intersect_quadric(self.cell.outer, p, d, far=True)
        self._exit_outer(idx, p + t[:, None] * d, d, kind, row, a, b, air)

    def _exit_outer(self, idx, p4, d4, kind, row, a, b, air):
        cell = self.cell
        srow, _, _ = self.sticker_at(p4)
        back = srow >= 0
        kind[idx[back]], row[idx[back]] = STICKER_BACK, -1
        idx, p4, d4 = idx[~back], p4[~back], d4[~back]
        d5, tir = refract(d4, quadric_normal(cell.outer, p4), cell.n_acrylic / cell.n_air)
        kind[idx[tir]], row[idx[tir]] = TIR, -1
        idx, p4, d5 = idx[~tir], p4[~tir], d5[~tir]
        air(idx, cell.to_global(p4), rows_times(d5, cell.R.T))

    # ---- reflectance ------------------------------------------------------------------------
    def shade(self, kind, row, a, b, ha, hb):
        v = np.empty(len(kind))
        const = {PLATE: PLATE_GREY, TIR: TIR_GREY, STICKER_BACK: BACK_OF_LABEL, RAM: RAM_GREY}
        for k, val in const.items():
            v[kind == k] = val
        m = kind == BACKDROP
        v[m] = 0.40 + 0.05 * np.sin(3 * a[m]) * np.cos(4 * b[m])
        m = kind == STICKER_FRONT
        v[m] = self.stickers.sample(row[m], a[m], b[m], ha[m], hb[m], self.layout.cell.marker_mm)
        for k, ring in ((PEDESTAL, self.layout.pedestal), (CAP, self.layout.cap)):
            m = kind == k
            v[m] = self.rings.sample(row[m], a[m], b[m], ha[m], hb[m], ring.marker_mm)
        m = kind >= POST0
        if m.any():
            mk = self.layout.control[0].marker_mm
            v[m] = self.posts.sample(row[m], a[m], b[m], ha[m], hb[m], mk)
        m = kind == MEMBRANE
        if self.layout.membrane_style == "aruco":
            v[m] = self.membrane_table.sample(row[m], a[m], b[m], ha[m], hb[m],
                                              self.layout.membrane_aruco.marker_mm)
        else:
            v[m] = self.charuco.sample(a[m], b[m], ha[m], hb[m])
        return v
