<!--
  Barrett BH8-280 three-fingered hand, written for fsjax from published kinematic numbers.

  Sources (numbers read, nothing copied):
    [G] GraspIt!  models/robots/Barrett/Barrett.xml (graspit-simulator/graspit):
        DH link lengths a = 50 / 70 / 55 mm, spread 0..180 deg, distal theta = d/3 + 40 deg,
        finger bases at x = +-25 mm and y = -50 mm.
    [O] OpenRAVE  src/robots/barretthand.kinbody.xml (rdiankov/openrave):
        knuckles at +-25 mm, finger 3 at 50 mm, links 50 / 70 mm, flexion 0..140 deg,
        distal mimic = 0.33333 * proximal + 0.8727 rad.
    [J] jhu-lcsr/barrett_model  models/hand.urdf.xacro (ROS bh280 description):
        proximal (spread) joints at (-+25, 0, 41.5) mm, flexion joints 50 mm out and 33.9 mm up
        (z = 75.4 mm), finger 3 flexion joint at (0, 50, 75.4) mm, medial link 69.94 mm with a
        3 mm inner offset of the distal joint, distal frame turned 45 deg, distal joint 0..48 deg,
        primitive collision boxes (palm 76 x 46 x 12 mm plate at z = 72.4 mm, spine, knuckles),
        distal inner pad box 52 x 11 x 23 mm turned back 6 deg, and the masses
        palm 0.50573 kg, knuckle 0.14109 kg, medial 0.062139 kg, distal 0.041377 kg.
  Pad: [J] gives the distal inner box as 52 mm long; the real fingertip's inner face is flat
  along the link and rounds over its end. We model the whole distal link as one capsule along
  the link, 52 mm long overall, radius 8 mm (16 mm thick, as the link), whose flat-most line is
  [J]'s pad face: a flat face of 36 mm, then the rounded tip, whose normal turns from the face
  normal to the link direction, so a flexed finger can still push at an object with its tip.
  Distal offset: [G] 40 deg, [J] 45 - 6 = 39 deg for the pad face, [O] 50 deg; we take [J]'s.

  Frames (hand base = wrist flange, fixed at the origin; scenes add a movable base):
    z = approach direction (out of the palm), finger 3 on +y, fingers 1, 2 at x = -25 / +25 mm.
    Every finger frame has x along the link (outward at zero flexion), z = the inner (grasping)
    side, and flexion is a rotation about -y, so positive flexion curls the finger towards the
    palm axis.
  Finger k of fsjax = Barrett finger k+1 (f0 = F1, f1 = F2 on the shared spread, f2 = F3 fixed).

  Joints: f0_spread, f0_prox, f0_dist, f1_spread, f1_prox, f1_dist, f2_prox, f2_dist.
    The two spread joints are one gear train in the real hand: an equality keeps f1_spread =
    f0_spread (rigid, no breakaway). Proximal and distal are separate joints with NO equality:
    the nominal 1/3 coupling lives in fsjax.hand.Hand.qpos and in the controller, so the
    TorqueSwitch breakaway (proximal stopped by the object, distal still closing) is
    representable.
  Actuators (position servos; gains are a starting point for realisation, document changes):
    spread  kp 2.0 N m/rad, force +-2.0 N m   (drives f0_spread, f1_spread follows the equality)
    fK_prox kp 3.0 N m/rad, force +-1.5 N m
    fK_dist kp 1.5 N m/rad, force +-0.75 N m
  Sites fingertip_k: centre of the distal pad face, x along the link to the tip, z = outward pad
  normal (the push direction). Geoms are boxes and the three capsule pads (MJX-friendly: a
  sphere against either is closed form); pads are named pad_0, pad_1, pad_2.
-->
<mujoco model="barrett_bh8_280">
  <compiler angle="radian" autolimits="true"/>

  <default>
    <joint damping="0.05" armature="0.001"/>
    <geom type="box" contype="1" conaffinity="1" condim="3" friction="1.0 0.005 0.0001"
          rgba="0.75 0.75 0.78 1"/>
    <default class="pad">
      <geom condim="4" friction="1.0 0.01 0.0001" rgba="0.15 0.15 0.15 1"/>
    </default>
    <site type="sphere" size="0.002" rgba="1 0 0 1"/>
  </default>

  <worldbody>
    <body name="palm" pos="0 0 0">
      <inertial pos="-0.000051 0.0050433 0.036671" mass="0.50573"
                fullinertia="0.000038374 0.00022405 0.00020045 -0.00000005604 -0.000042034 0.00000013283"/>
      <geom name="palm_wrist" pos="0 0 0.021" size="0.040 0.040 0.021"/>
      <geom name="palm_spine" pos="0 0.01105 0.05768" size="0.012 0.054 0.0165"/>
      <geom name="palm_plate" pos="0 0 0.07243" size="0.038 0.023 0.006"/>
      <geom name="palm_knuckle_2" pos="0 0.05 0.07527" size="0.012 0.015 0.015"/>

      <!-- finger 0 (Barrett F1): spread about -z, points along -y at spread 0 -->
      <body name="f0_knuckle" pos="-0.025 0 0.0415" quat="0.70710678 0 0 -0.70710678">
        <inertial pos="0.023133 0 0.00052792" mass="0.14109"
                  diaginertia="0.000004872 0.000076588 0.000077733"/>
        <joint name="f0_spread" type="hinge" axis="0 0 -1" range="0 3.14159265"/>
        <geom name="f0_knuckle_box" pos="0.03217 0 0.01674" size="0.033 0.012 0.0165"/>
        <geom name="f0_knuckle_hub" pos="0.05 0 0.034" size="0.015 0.012 0.015"/>
        <body name="f0_prox" pos="0.05 0 0.0339">
          <inertial pos="0.023133 0 0.00078642" mass="0.062139"
                    diaginertia="0.000004872 0.000076588 0.000077733"/>
          <joint name="f0_prox" type="hinge" axis="0 -1 0" range="0 2.44346095"/>
          <geom name="f0_prox_spine" pos="0.035 0 0.003" size="0.035 0.0095 0.003"/>
          <geom name="f0_prox_cover" pos="0.03894 0 0.00376" size="0.0155 0.0115 0.0095"/>
          <body name="f0_dist" pos="0.06994 0 0.003" quat="0.92387953 0 -0.38268343 0">
            <inertial pos="0.022825 0 0.0010491" mass="0.041377"
                      diaginertia="0.0000031582 0.000038376 0.000037275"/>
            <joint name="f0_dist" type="hinge" axis="0 -1 0" range="0 0.83775804"/>
            <geom name="pad_0" class="pad" type="capsule" pos="0.025124 0 -0.001246"
                  quat="0.66913061 0 0.74314483 0" size="0.008 0.018"/>
            <site name="fingertip_0" pos="0.02596 0 0.00671" quat="0.99862953 0 0.05233596 0"/>
          </body>
        </body>
      </body>

      <!-- finger 1 (Barrett F2): spread about +z (mirror of finger 0) -->
      <body name="f1_knuckle" pos="0.025 0 0.0415" quat="0.70710678 0 0 -0.70710678">
        <inertial pos="0.023133 0 0.00052792" mass="0.14109"
                  diaginertia="0.000004872 0.000076588 0.000077733"/>
        <joint name="f1_spread" type="hinge" axis="0 0 1" range="0 3.14159265"/>
        <geom name="f1_knuckle_box" pos="0.03217 0 0.01674" size="0.033 0.012 0.0165"/>
        <geom name="f1_knuckle_hub" pos="0.05 0 0.034" size="0.015 0.012 0.015"/>
        <body name="f1_prox" pos="0.05 0 0.0339">
          <inertial pos="0.023133 0 0.00078642" mass="0.062139"
                    diaginertia="0.000004872 0.000076588 0.000077733"/>
          <joint name="f1_prox" type="hinge" axis="0 -1 0" range="0 2.44346095"/>
          <geom name="f1_prox_spine" pos="0.035 0 0.003" size="0.035 0.0095 0.003"/>
          <geom name="f1_prox_cover" pos="0.03894 0 0.00376" size="0.0155 0.0115 0.0095"/>
          <body name="f1_dist" pos="0.06994 0 0.003" quat="0.92387953 0 -0.38268343 0">
            <inertial pos="0.022825 0 0.0010491" mass="0.041377"
                      diaginertia="0.0000031582 0.000038376 0.000037275"/>
            <joint name="f1_dist" type="hinge" axis="0 -1 0" range="0 0.83775804"/>
            <geom name="pad_1" class="pad" type="capsule" pos="0.025124 0 -0.001246"
                  quat="0.66913061 0 0.74314483 0" size="0.008 0.018"/>
            <site name="fingertip_1" pos="0.02596 0 0.00671" quat="0.99862953 0 0.05233596 0"/>
          </body>
        </body>
      </body>

      <!-- finger 2 (Barrett F3): no spread, fixed opposite, points along +y -->
      <body name="f2_prox" pos="0 0.05 0.0754" quat="0.70710678 0 0 0.70710678">
        <inertial pos="0.023133 0 0.00078642" mass="0.062139"
                  diaginertia="0.000004872 0.000076588 0.000077733"/>
        <joint name="f2_prox" type="hinge" axis="0 -1 0" range="0 2.44346095"/>
        <geom name="f2_prox_spine" pos="0.035 0 0.003" size="0.035 0.0095 0.003"/>
        <geom name="f2_prox_cover" pos="0.03894 0 0.00376" size="0.0155 0.0115 0.0095"/>
        <body name="f2_dist" pos="0.06994 0 0.003" quat="0.92387953 0 -0.38268343 0">
          <inertial pos="0.022825 0 0.0010491" mass="0.041377"
                    diaginertia="0.0000031582 0.000038376 0.000037275"/>
          <joint name="f2_dist" type="hinge" axis="0 -1 0" range="0 0.83775804"/>
          <geom name="pad_2" class="pad" type="capsule" pos="0.025124 0 -0.001246"
                quat="0.66913061 0 0.74314483 0" size="0.008 0.018"/>
          <site name="fingertip_2" pos="0.02596 0 0.00671" quat="0.99862953 0 0.05233596 0"/>
        </body>
      </body>
    </body>
  </worldbody>

  <contact>
    <!-- the knuckle housings sit inside the palm casting and share one gear train; finger 3's
         proximal link turns in the palm's own knuckle (the palm is welded to the world, so
         MuJoCo's parent filter does not apply to its children) -->
    <exclude body1="palm" body2="f0_knuckle"/>
    <exclude body1="palm" body2="f2_prox"/>
    <exclude body1="palm" body2="f1_knuckle"/>
    <exclude body1="f0_knuckle" body2="f1_knuckle"/>
  </contact>

  <equality>
    <joint name="spread_gear" joint1="f1_spread" joint2="f0_spread" polycoef="0 1 0 0 0"/>
  </equality>

  <actuator>
    <position name="spread" joint="f0_spread" kp="2.0" ctrlrange="0 3.14159265" forcerange="-2.0 2.0"/>
    <position name="f0_prox" joint="f0_prox" kp="3.0" ctrlrange="0 2.44346095" forcerange="-1.5 1.5"/>
    <position name="f1_prox" joint="f1_prox" kp="3.0" ctrlrange="0 2.44346095" forcerange="-1.5 1.5"/>
    <position name="f2_prox" joint="f2_prox" kp="3.0" ctrlrange="0 2.44346095" forcerange="-1.5 1.5"/>
    <position name="f0_dist" joint="f0_dist" kp="1.5" ctrlrange="0 0.83775804" forcerange="-0.75 0.75"/>
    <position name="f1_dist" joint="f1_dist" kp="1.5" ctrlrange="0 0.83775804" forcerange="-0.75 0.75"/>
    <position name="f2_dist" joint="f2_dist" kp="1.5" ctrlrange="0 0.83775804" forcerange="-0.75 0.75"/>
  </actuator>
</mujoco>
