"""Tests of tavr_metrics on cases with known answers and on CalculiX results.

    python3 -m unittest -v test_tavr_metrics          # from workflows/abaqus/

`FrdFrameCheck` needs a frame-alone crimp solved by CalculiX: the Rust test
`stages/deck/tests/abaqus_metrics.rs` runs one and passes its `.frd` file and the radial force
that `tavr_deck::frame_check` read from the same solve's `.dat` reactions
(TAVR_FRAME_FRD, TAVR_FRAME_FORCE_N); without them it is skipped.
"""

from __future__ import division, print_function

import math
import os
import unittest

import numpy as np

import tavr_metrics as m


def ring(r, n=720, z=0.0, centre=(0.0, 0.0)):
    t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    return np.stack([centre[0] + r * np.cos(t), centre[1] + r * np.sin(t), np.full(n, z)], 1)


class EnergyRatio(unittest.TestCase):
    def test_start_of_step_is_left_out(self):
        # The first frame has ALLIE 1 % of its peak and a ratio of 1: not counted.
        ke = [0.01, 0.2, 0.5, 0.3]
        ie = [0.01, 10.0, 20.0, 30.0]
        top, last = m.energy_ratio(ke, ie)
        self.assertAlmostEqual(top, 0.025)
        self.assertAlmostEqual(last, 0.01)

    def test_no_internal_energy(self):
        self.assertEqual(m.energy_ratio([0.0, 0.0], [0.0, 0.0]), (None, None))


class Stress(unittest.TestCase):
    def test_pure_shear(self):
        # S12 = tau alone: principal values +tau, 0, -tau.
        self.assertAlmostEqual(m.max_principal([[0, 0, 0, 7.0, 0, 0]])[0], 7.0)

    def test_rotated_uniaxial(self):
        # Uniaxial 100 MPa along (1, 1, 0)/sqrt 2: S11 = S22 = S12 = 50.
        s = m.max_principal([[50.0, 50.0, 0.0, 50.0, 0.0, 0.0], [-3.0, -1.0, -2.0, 0, 0, 0]])
        self.assertAlmostEqual(s[0], 100.0)
        self.assertAlmostEqual(s[1], -1.0)

    def test_max_on_a_set(self):
        self.assertEqual(m.max_on([1, 2, 3, 4], [5.0, 9.0, 1.0, 7.0], {1, 3, 4}), 7.0)
        self.assertIsNone(m.max_on([1, 2], [5.0, 9.0], {8}))


class RadialForce(unittest.TestCase):
    def test_outward_sum_of_radial_components(self):
        # The case of tavr_deck::frame_check's own unit test: reactions pointing inwards,
        # 3 N + 4 N outward; tangential parts do not count.
        x = [[10.0, 0.0, 0.0], [0.0, 10.0, 0.0]]
        f = [[-3.0, 0.5, 0.0], [2.0, -4.0, 0.0]]
        self.assertAlmostEqual(m.radial_force(x, f, [0, 0, 0], [0, 0, 1]), 7.0)

    def test_axis_anywhere(self):
        # A uniform inward pressure on a ring about a tilted, shifted axis: n nodes x 2 N.
        a = np.array([1.0, 2.0, 2.0]) / 3.0
        e1 = np.cross(a, [1.0, 0, 0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(a, e1)
        c = np.array([5.0, -3.0, 40.0])
        t = np.linspace(0, 2 * np.pi, 36, endpoint=False)
        radial = np.outer(np.cos(t), e1) + np.outer(np.sin(t), e2)
        x = c + 12.0 * radial + 4.0 * a
        self.assertAlmostEqual(m.radial_force(x, -2.0 * radial, c, a), 72.0)


class GapArea(unittest.TestCase):
    def test_frame_against_the_wall_leaves_no_gap(self):
        self.assertAlmostEqual(m.gap_area(ring(10.0), ring(10.0), [0, 0, 0], [0, 0, 1]), 0.0)

    def test_one_open_sector(self):
        # Wall at r = 10 except a 30 degree sector (15 bins of 2) at r = 12: the gap is that
        # annular sector, (30/360) pi (12^2 - 10^2) = 11.519 mm^2.
        # Nodes half a step off the bin edges, so that none sits on one.
        t = (np.arange(7200) + 0.5) * (2 * np.pi / 7200)
        r = np.where((t >= np.radians(60)) & (t < np.radians(90)), 12.0, 10.0)
        tissue = np.stack([r * np.cos(t), r * np.sin(t), np.zeros_like(t)], 1)
        # e1 = a x (1, 0, 0) for a = z is +y: angles count from +y; the sector is symmetric
        # under that shift of 90 degrees (60-90 becomes 330-360, still 15 whole bins).
        area = m.gap_area(ring(10.0), tissue, [0, 0, 0], [0, 0, 1])
        self.assertAlmostEqual(area, 30.0 / 360.0 * math.pi * 44.0, places=6)

    def test_ellipse_around_a_circle(self):
        # Frame circle r = 10 in an elliptic lumen 12 x 10: pi (12 * 10 - 100) = 62.83 mm^2;
        # the innermost node per 2 degree bin makes the sum slightly low.
        t = np.linspace(0, 2 * np.pi, 7200, endpoint=False)
        tissue = np.stack([12.0 * np.cos(t), 10.0 * np.sin(t), np.zeros_like(t)], 1)
        area = m.gap_area(ring(10.0), tissue, [0, 0, 0], [0, 0, 1])
        self.assertLess(abs(area - 20.0 * math.pi) / (20.0 * math.pi), 0.03)

    def test_frame_envelope_spans_its_cells(self):
        # Frame nodes only at 12 strut crossings (every 30 degrees) on r = 10: the skirt
        # between them seals, so a wall at r = 10 leaves (almost) no gap; a wall at r = 11
        # leaves about pi (121 - 100).
        crossings = ring(10.0, n=12)
        self.assertLess(m.gap_area(crossings, ring(10.0), [0, 0, 0], [0, 0, 1]), 0.5)
        a = m.gap_area(crossings, ring(11.0), [0, 0, 0], [0, 0, 1])
        self.assertLess(abs(a - 21.0 * math.pi) / (21.0 * math.pi), 0.02)

    def test_only_the_slab_counts(self):
        # A wide tissue ring 5 mm above the plane is out of the slab: no gap.
        frame = ring(10.0)
        tissue = np.concatenate([ring(10.0), ring(14.0, z=5.0)])
        self.assertAlmostEqual(m.gap_area(frame, tissue, [0, 0, 0], [0, 0, 1]), 0.0)

    def test_leaflets_inside_the_frame_do_not_close_the_gap(self):
        # Leaflet nodes at r = 9 (inside the frame's r = 10) and the wall at 11.
        tissue = np.concatenate([ring(9.0), ring(11.0)])
        a = m.gap_area(ring(10.0), tissue, [0, 0, 0], [0, 0, 1])
        self.assertLess(abs(a - 21.0 * math.pi) / (21.0 * math.pi), 0.02)


class Metrics(unittest.TestCase):
    def test_every_field(self):
        out = m.metrics(
            allke=[0.0, 1.0],
            allie=[1.0, 100.0],
            cpress_labels=[1, 2, 3],
            cpress=[0.1, 0.4, 0.2],
            annulus_nodes={1, 2},
            lvot_nodes={3},
            calcium_stress=np.zeros((0, 6)),
            frame_xyz=ring(10.0, n=4),
            frame_forces=-ring(1.0, n=4),
            tissue_xyz=ring(10.0),
            centre=[0, 0, 0],
            axis=[0, 0, 1],
        )
        self.assertEqual(out["format"], m.FORMAT)
        self.assertAlmostEqual(out["ke_ie_ratio_final"], 0.01)
        self.assertEqual(out["max_contact_pressure_annulus_mpa"], 0.4)
        self.assertEqual(out["max_contact_pressure_lvot_mpa"], 0.2)
        self.assertIsNone(out["max_principal_stress_calcium_mpa"])
        self.assertAlmostEqual(out["frame_radial_force_n"], 4.0)


def read_frd_nodes_and_forces(path):
    """Node coordinates and the last FORC block of a CalculiX .frd file (ASCII): node
    records are ' -1', the node number in 10 columns, then 12-column values (CalculiX 2.20
    User's Manual, "Result format")."""
    coords, forces = {}, {}
    block = None
    with open(path) as f:
        for line in f:
            if line.startswith("    2C"):
                block = "nodes"
            elif line.startswith(" -4"):
                name = line[5:11].strip()
                block = "forces" if name == "FORC" else "other"
                if block == "forces":
                    forces = {}
            elif line.startswith(" -3"):
                block = None
            elif line.startswith(" -1") and block in ("nodes", "forces"):
                node = int(line[3:13])
                vals = [float(line[13 + 12 * k : 25 + 12 * k]) for k in range(3)]
                (coords if block == "nodes" else forces)[node] = vals
    return coords, forces


@unittest.skipUnless(os.environ.get("TAVR_FRAME_FRD"), "needs a CalculiX frame check's .frd")
class FrdFrameCheck(unittest.TestCase):
    def test_radial_force_equals_the_dat_reactions(self):
        coords, forces = read_frd_nodes_and_forces(os.environ["TAVR_FRAME_FRD"])
        ids = sorted(forces)
        self.assertGreater(len(ids), 100)
        x = np.array([coords[i] for i in ids])
        f = np.array([forces[i] for i in ids])
        got = m.radial_force(x, f, [0.0, 0.0, 0.0], [0.0, 0.0, 1.0])
        want = float(os.environ["TAVR_FRAME_FORCE_N"])
        print("radial force: .frd + tavr_metrics %.6g N, .dat + frame_check %.6g N" % (got, want))
        # The .frd holds 6 significant digits, the .dat more.
        self.assertLess(abs(got - want) / abs(want), 1e-3)


if __name__ == "__main__":
    unittest.main()
