<!--
  IV-Posterior Fetch-like tabletop (docs/fetch.md). Written for this project;
  conventions follow gym's Fetch envs (openai/gym gym/envs/robotics; "gym X" below
  is a file there; docs/fetch.md "Sources").

  Frames: the gripper body uses gym's convention, local +x = approach axis.
  The "down" orientation is quat (1,0,1,0)/sqrt(2) (gym utils.py), which maps
  local x -> world -z and local y -> world y (fingers open along world y).

  Collision groups (contype / conaffinity bits), so that only useful pairs are
  tested:  1 = static (table top), 2 = puck, 4 = fingers, 8 = palm.
    table:   contype 1, conaffinity 0
    puck:    contype 2, conaffinity 1|4|8  -> puck-table, puck-finger, puck-palm
    fingers: contype 4, conaffinity 0      -> (finger-table: explicit <pair>s below)
    palm:    contype 8, conaffinity 0      -> only the puck (it cannot reach the table)
  finger-finger and finger-palm never collide (gym assets/fetch/shared.xml
  excludes finger-finger as well).
-->
<mujoco model="ivpost_fetch_tabletop">
  <!-- MuJoCo 2.2.2 doc/changelog.rst: needs limited="true" on every ranged joint.
       inertiafromgeom "auto": bodies with an <inertial> keep it ("true" would
       silently replace the gripper/finger masses by geom volumes). -->
  <compiler angle="radian" coordinate="local" inertiafromgeom="auto"/>
  <!-- gym assets/fetch/push.xml: timestep 0.002, warmstart; default Euler/Newton -->
  <!-- multiccd (present in 2.2.2, mjENBL_MULTICCD): several contact points for
       the convex finger/palm-puck pairs instead of MPR's single point; without
       it a grasped puck creeps ~5-10x faster. Puck-table is plane-cylinder, which
       is not affected. -->
  <option timestep="0.002">
    <flag warmstart="enable" multiccd="enable"/>
  </option>
  <!-- fixed buffers (2.2.x): at most ~20 contacts are possible here; the
       smaller arena keeps mjData ~4 MB instead of ~11 MB -->
  <size nconmax="60" njmax="300"/>

  <worldbody>
    <!-- floor: gym push.xml plane pos/size. Visual only: nothing can reach it,
         because the table top below is an (infinite) collision plane. -->
    <geom name="floor0" type="plane" pos="0.8 0.75 0" size="0.85 0.7 1"
          contype="0" conaffinity="0" rgba="0.6 0.6 0.6 1"/>

    <!-- table: gym push.xml body pos (1.3, 0.75, 0.2), box half-size
         (0.25, 0.35, 0.2), so the top is at z = 0.4. The box is visual; the
         collision surface is the plane table0:top at z = 0.4 (docs/fetch.md,
         "Why a plane"): in MuJoCo 2.2.2 a cylinder on a box goes through the
         one-point convex (MPR) path, and the puck rocks, sinks ~2.4 mm and
         yaws; the plane-cylinder routine gives a flat 3-point support. The
         plane is a world geom (a plane inside a static body got its contacts
         generated twice in 2.2.2).
         Its friction is negligible so that MuJoCo's element-wise max (MuJoCo
         2.2.2 doc/modeling.rst) makes puck-table contacts use the puck's own frictions. -->
    <geom name="table0:top" type="plane" pos="1.3 0.75 0.4" size="0.25 0.35 0.01"
          friction="0.0001 0.00001 0.00001" contype="1" conaffinity="0" rgba="0.8 0.7 0.5 1"/>
    <body name="table0" pos="1.3 0.75 0.2">
      <geom name="table0" type="box" size="0.25 0.35 0.2" mass="2000"
            contype="0" conaffinity="0" rgba="0.8 0.7 0.5 1"/>
    </body>

    <!-- render-only goal marker -->
    <site name="target0" pos="1.3 0.75 0.5" size="0.02" rgba="1 0 0 0.5" type="sphere"/>

    <!-- mocap target: visual only (gym robot.xml) -->
    <body name="robot0:mocap" mocap="true" pos="1.342 0.749 0.555" quat="0.70710678 0 0.70710678 0">
      <geom type="box" size="0.005 0.005 0.005" contype="0" conaffinity="0" rgba="0 0.5 0 0.3"/>
    </body>

    <!-- gripper: a free body welded to the mocap (equality below). Origin = the
         weld point; grip site 0.02 along +x like gym's robot0:grip (gym robot.xml). -->
    <body name="robot0:gripper_link" pos="1.342 0.749 0.555" quat="0.70710678 0 0.70710678 0">
      <freejoint name="robot0:gripper_joint"/>
      <inertial pos="0 0 0" mass="1.5" diaginertia="0.005 0.005 0.005"/>
      <!-- palm: bottom face 0.052 above the grip site -->
      <geom name="robot0:palm" type="box" pos="-0.04 0 0" size="0.008 0.065 0.0135"
            contype="8" conaffinity="0" rgba="0.3 0.3 0.3 1"/>
      <site name="robot0:grip" pos="0.02 0 0" size="0.008" rgba="1 0 0 1" type="sphere"/>

      <!-- fingers: slide joints range 0..0.05, mass 4, armature 100, damping 1000,
           finger box 0.007 x 0.0135 cross-section, friction 1 0.05 0.01, condim 4
           (gym robot.xml, shared.xml). Our finger is shorter along the approach axis
           (half-length 0.032 instead of 0.0385) so that the tip is 0.012 below
           the grip site: at Push's initial grip height (z ~ 0.4136) the tips
           clear the table top by ~1.6 mm (docs/fetch.md, "Push").
           Contact softness: solmix 1000 makes every finger contact use the
           finger's solref/solimp (friction and condim still follow MuJoCo's
           max rule). With MuJoCo's default 0.02 s / 0.9 the kp 30000 fingers
           sink mm-deep into the round puck and a held puck creeps down by
           0.05-0.16 mm per env step (without multiccd small pucks are even
           squeezed out sideways); 0.004 s (= 2 timesteps, the refsafe
           minimum) and impedance 0.99 hold 0.3-5 kg pucks with ~0.002 mm per
           step of creep (docs/fetch.md, "Grasping"). -->
      <body name="robot0:r_gripper_finger_link" pos="0 0.0159 0">
        <inertial pos="0 0 0" mass="4" diaginertia="0.1 0.1 0.1"/>
        <joint name="robot0:r_gripper_finger_joint" type="slide" axis="0 1 0"
               range="0 0.05" limited="true" armature="100" damping="1000"/>
        <geom name="robot0:r_gripper_finger_link" type="box" pos="0 -0.008 0" size="0.032 0.007 0.0135"
              condim="4" friction="1 0.05 0.01" solmix="1000" solref="0.004 1" solimp="0.99 0.99 0.001" contype="4" conaffinity="0" rgba="0.4 0.4 0.4 1"/>
      </body>
      <body name="robot0:l_gripper_finger_link" pos="0 -0.0159 0">
        <inertial pos="0 0 0" mass="4" diaginertia="0.1 0.1 0.1"/>
        <joint name="robot0:l_gripper_finger_joint" type="slide" axis="0 -1 0"
               range="0 0.05" limited="true" armature="100" damping="1000"/>
        <geom name="robot0:l_gripper_finger_link" type="box" pos="0 0.008 0" size="0.032 0.007 0.0135"
              condim="4" friction="1 0.05 0.01" solmix="1000" solref="0.004 1" solimp="0.99 0.99 0.001" contype="4" conaffinity="0" rgba="0.4 0.4 0.4 1"/>
      </body>
    </body>

    <!-- puck: free cylinder, defaults = PuckParams (2 kg, r = h = 0.025, MuJoCo's
         default frictions; gym push.xml object0: damping 0.01, condim 3). -->
    <body name="object0" pos="1.25 0.53 0.425">
      <joint name="object0:joint" type="free" damping="0.01"/>
      <geom name="object0" type="cylinder" size="0.025 0.025" mass="2" condim="3"
            friction="1 0.005 0.0001" contype="2" conaffinity="13" rgba="0.2 0.4 0.9 1"/>
      <site name="object0" pos="0 0 0" size="0.02" rgba="1 0 0 0.5" type="sphere"/>
    </body>

    <light directional="true" pos="0 0 4" dir="0 0 -1" diffuse="0.8 0.8 0.8"/>
  </worldbody>

  <!-- Finger-table contacts (docs/fetch.md, "Push"): with MuJoCo's max rule
       they would get the fingers' sliding friction 1, and a gripper pressed
       onto the table (a[2] < 0, the mocap up to 5 cm below it) could then not
       move sideways at all: the weld's lateral pull is smaller than mu times
       its downward pull. Explicit pairs give them friction 0.1, so pressing
       down does not lock a push; finger-puck contacts keep (1, 0.05, 0.01). -->
  <contact>
    <pair geom1="robot0:r_gripper_finger_link" geom2="table0:top" condim="3"
          friction="0.1 0.1 0.005 0.0001 0.0001" solref="0.004 1" solimp="0.99 0.99 0.001"/>
    <pair geom1="robot0:l_gripper_finger_link" geom2="table0:top" condim="3"
          friction="0.1 0.1 0.005 0.0001 0.0001" solref="0.004 1" solimp="0.99 0.99 0.001"/>
  </contact>

  <!-- gym shared.xml: weld mocap -> gripper, solimp 0.9 0.95 0.001, solref 0.02 1 -->
  <equality>
    <weld name="robot0:mocap_weld" body1="robot0:mocap" body2="robot0:gripper_link"
          solimp="0.9 0.95 0.001" solref="0.02 1"/>
  </equality>

  <!-- gym pick_and_place.xml: position actuators kp 30000, ctrlrange 0..0.2 -->
  <actuator>
    <position name="robot0:r_gripper_finger_act" joint="robot0:r_gripper_finger_joint"
              kp="30000" ctrllimited="true" ctrlrange="0 0.2"/>
    <position name="robot0:l_gripper_finger_act" joint="robot0:l_gripper_finger_joint"
              kp="30000" ctrllimited="true" ctrlrange="0 0.2"/>
  </actuator>
</mujoco>
