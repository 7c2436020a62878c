<!--
  IV-Posterior FetchBox (docs/fetchbox.md): the Fetch-like tabletop
  (../fetch/tabletop.xml, docs/fetch.md) plus a box with walls, fixed on the
  table, with an opening at table level in the wall that faces the puck's start
  region. Written for this project; the paper (shared/paper, "FetchBox") only
  says "a box with a hole at the bottom"; every number below is ours and is
  explained in docs/fetchbox.md.

  Layout (world frame, metres; table top z = 0.4; the initial grip xy is
  (1.342 .. 1.348, 0.749), docs/fetch.md "Tasks"):
    inner floor of the box  x 1.255 .. 1.435, y 0.79 .. 0.91 (centre 1.345, 0.85)
    walls                   0.01 thick, 0.08 high (top at z = 0.48)
    front wall (y 0.78 .. 0.79) has the hole: x 1.285 .. 1.405 (0.12 wide),
                            z 0.40 .. 0.455 (0.055 high). Puck heights 2h span
                            0.04 .. 0.06 (the paper's h range 0.02 .. 0.03), so
                            pucks with 2h < 0.055 (h < 0.0275) pass and taller
                            ones hit the lintel above the hole. The policies'
                            training puck (2h = 0.05) clears it by 5 mm.
  Everything the policies see stays inside the +-0.15 square around the
  initial grip xy that they were trained on: puck starts (the spec's prior,
  documented region x 1.245 .. 1.445, y 0.60 .. 0.68), the push goal
  (1.345, 0.85, table) and the pick-and-place goal (1.345, 0.85, 0.58).

  Collisions: the walls use the table's bits (contype 1, conaffinity 0), so
  they touch the puck only; the gripper passes through them (docs/fetchbox.md,
  "Why the gripper ignores the box"). Their friction is negligible like the
  table's, so by MuJoCo's element-wise max (MuJoCo 2.2.2 doc/modeling.rst) every puck-box
  contact uses the puck's own frictions.
  The walls are world geoms (static), like table0:top.
-->
<mujoco model="ivpost_fetchbox">
  <include file="../fetch/tabletop.xml"/>

  <!-- Stiff walls: solmix 1000 makes every puck-wall contact use the wall's
       solref/solimp (the fingers' stiff values, tabletop.xml). With MuJoCo's
       default 0.02 s / 0.9, a policy that keeps pushing a tall puck into the
       lintel (the weld can push with ~1 kN) squeezes it 5 mm under the
       lintel and through the hole. -->
  <default>
    <default class="fetchbox:wall">
      <geom type="box" friction="0.0001 0.00001 0.00001" contype="1" conaffinity="0"
            solmix="1000" solref="0.004 1" solimp="0.99 0.99 0.001" rgba="0.55 0.35 0.2 1"/>
    </default>
  </default>

  <worldbody>
    <!-- back wall (far side, y 0.91 .. 0.92), x 1.245 .. 1.445 -->
    <geom name="fetchbox:back" class="fetchbox:wall" pos="1.345 0.915 0.44" size="0.1 0.005 0.04"/>
    <!-- side walls, y 0.79 .. 0.91 -->
    <geom name="fetchbox:left" class="fetchbox:wall" pos="1.25 0.85 0.44" size="0.005 0.06 0.04"/>
    <geom name="fetchbox:right" class="fetchbox:wall" pos="1.44 0.85 0.44" size="0.005 0.06 0.04"/>
    <!-- front wall (y 0.78 .. 0.79), in three pieces around the hole -->
    <geom name="fetchbox:front_left" class="fetchbox:wall" pos="1.265 0.785 0.44" size="0.02 0.005 0.04"/>
    <geom name="fetchbox:front_right" class="fetchbox:wall" pos="1.425 0.785 0.44" size="0.02 0.005 0.04"/>
    <!-- the lintel above the hole: z 0.455 .. 0.48 -->
    <geom name="fetchbox:lintel" class="fetchbox:wall" pos="1.345 0.785 0.4675" size="0.06 0.005 0.0125"/>

    <!-- Not geometry: the box's inner volume (half-extents x, y, z) that
         ivpost/envs/fetchbox reads for the goals and the inside-the-box test,
         so that this file is the one place the box is defined. -->
    <site name="fetchbox:inner" type="box" pos="1.345 0.85 0.44" size="0.09 0.06 0.04"
          rgba="0.2 0.8 0.2 0.15"/>
    <!-- the hole's opening (half-extents), read by the tests -->
    <site name="fetchbox:hole" type="box" pos="1.345 0.785 0.4275" size="0.06 0.005 0.0275"
          rgba="0.8 0.2 0.2 0.3"/>
  </worldbody>
</mujoco>
