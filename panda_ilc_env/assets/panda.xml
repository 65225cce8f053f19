<!--
  Franka Emika Panda arm (7 revolute joints, no finger joints) for panda-ilc.

  Self-contained: no meshes, no external files. All geometry is primitive.
  See README.md in this directory for the source of every figure. In short:
    [MEN]   MuJoCo Menagerie franka_emika_panda/panda.xml (body poses, masses,
            centres of mass, full inertias, armature, hand pose/mass).
    [DS]    Franka Emika Panda datasheet / FCI docs (joint ranges, torque limits).
    [DH]    Franka's published modified-DH parameters (same numbers as the body
            poses from [MEN]).
    [FSC]   franka_description (franka_ros) self-collision capsules, the coarse
            model the real controller uses for self-collision checking.
    [GAZ]   Gaz, Cognetti, Oliva, Robuffo Giordano, De Luca, "Dynamic
            identification of the Franka Emika Panda robot with retrieval of
            feasible parameters using penalty-based optimization", IEEE RA-L 2019.
    [OURS]  our choice (documented where used).
-->
<mujoco model="panda_ilc">
  <compiler angle="radian" autolimits="true"/>

  <!-- [OURS] 1 kHz, as Franka's torque interface (FCI) runs at 1 kHz. Gravity is
       MuJoCo's default (0 0 -9.81). -->
  <option timestep="0.001" integrator="implicitfast"/>

  <visual>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5" specular="0.1 0.1 0.1"/>
    <global offwidth="640" offheight="480"/>
    <!-- [OURS] 1024 px shadow map (MuJoCo's default 4096): headless software (EGL/llvmpipe)
         rendering takes about half as long per frame, at 480x360 frames it looks the same. -->
    <quality shadowsize="1024"/>
  </visual>

  <default>
    <default class="panda">
      <!-- Joints.
           armature 0.1     [MEN] (same value on every joint in Menagerie).
           damping 0.1 N*m*s/rad, frictionloss 0.05 N*m  [OURS] on all joints.
             Joint 1: the paper's torque budget on joint 1 is only +/-0.7 N*m;
             [GAZ] identified a Coulomb-like friction of ~0.5 N*m on the real
             joint 1, which would leave almost no budget, so the default model
             uses a small value; the environment scales it.
             Joints 2-7: Menagerie uses damping=1 as one class-wide default for
             its position servos (not an identified value) and no frictionloss,
             so we use the same small values as on joint 1.
           range default +/-2.8973 rad [DS] (joints 1, 3, 5, 7). -->
      <joint type="hinge" axis="0 0 1" limited="true" range="-2.8973 2.8973"
             armature="0.1" damping="0.1" frictionloss="0.05"/>
      <!-- Direct torque motors, gear 1. ctrlrange from [DS]: 87 N*m (joints 1-4),
           12 N*m (joints 5-7). This torque is applied ON TOP of gravity
           compensation (see gravcomp below), like Franka's torque interface. -->
      <motor gear="1" ctrllimited="true" ctrlrange="-87 87"/>
      <default class="visual">
        <geom contype="0" conaffinity="0" group="2" material="white"/>
        <default class="visual_dark">
          <geom material="black"/>
        </default>
      </default>
      <!-- Collision geoms: group 3 (hidden by default in the viewer/renderer). -->
      <default class="collision">
        <geom type="capsule" contype="1" conaffinity="1" group="3" rgba="0.9 0.3 0.3 0.4"/>
      </default>
    </default>
  </default>

  <asset>
    <!-- Colours [OURS], approximating Menagerie's materials. -->
    <material name="white" rgba="1 1 1 1" specular="0.5" shininess="0.25"/>
    <material name="off_white" rgba="0.902 0.922 0.929 1" specular="0.5" shininess="0.25"/>
    <material name="black" rgba="0.25 0.25 0.25 1" specular="0.5" shininess="0.25"/>
    <material name="light_blue" rgba="0.039 0.541 0.780 1" specular="0.5" shininess="0.25"/>
    <!-- Builtin (procedural) textures only, no files. -->
    <texture name="skybox" type="skybox" builtin="gradient" rgb1="0.6 0.75 0.9" rgb2="0.1 0.1 0.15"
             width="256" height="256"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.32 0.34 0.38" rgb2="0.24 0.26 0.3"
             width="256" height="256" mark="edge" markrgb="0.5 0.5 0.5"/>
    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0.1"/>
  </asset>

  <worldbody>
    <light name="top" pos="0 0 2.5" dir="0 0 -1" directional="true" diffuse="0.6 0.6 0.6"
           castshadow="true"/>
    <light name="side" pos="1.5 -1.5 2" dir="-1 1 -1" diffuse="0.3 0.3 0.3" castshadow="false"/>
    <geom name="floor" type="plane" size="2 2 0.05" material="grid"/>
    <!-- [OURS] fixed camera looking at the arm in the ready pose. -->
    <camera name="overview" pos="1.0 -0.9 0.8" xyaxes="0.715 0.699 0 -0.202 0.207 0.957"
            fovy="45"/>

    <!-- Body frames follow Franka's modified-DH parameters [DH], with the pos/quat
         values used by [MEN]: quat "1 -1 0 0" = -pi/2 about x (alpha=-pi/2),
         "1 1 0 0" = +pi/2 about x (alpha=+pi/2). MuJoCo normalises the quats.

         gravcomp="1" on every moving body (link1..hand) [OURS]: gravity is fully
         compensated by passive forces (qfrc_gravcomp), as on the real robot, where
         the torque commanded through Franka's torque interface is added on top of
         the controller's own gravity compensation. So ctrl = 0 means "hold against
         gravity" only; inertia, Coriolis, damping and friction remain. -->
    <body name="link0" childclass="panda">
      <!-- mass, ipos, fullinertia [MEN] (link0 is welded to the world, so they do
           not enter the dynamics). -->
      <inertial mass="0.629769" pos="-0.041018 -0.00014 0.049974"
                fullinertia="0.00315 0.00388 0.004285 8.2904e-7 0.00015 8.2299e-6"/>
      <!-- visual [OURS]: base column and rear connector housing -->
      <geom class="visual" type="cylinder" pos="0 0 0.07" size="0.07 0.07" material="off_white"/>
      <geom class="visual" type="box" pos="-0.075 0 0.05" size="0.075 0.065 0.05" material="off_white"/>
      <geom class="visual_dark" type="box" pos="-0.151 0 0.05" size="0.002 0.045 0.035"/>
      <!-- collision [FSC]: capsule at (-0.075 0 0.06) along x, r 0.06, length 0.03 -->
      <geom class="collision" fromto="-0.09 0 0.06 -0.06 0 0.06" size="0.06"/>

      <!-- link1: DH d1 = 0.333 [DH][MEN] -->
      <body name="link1" pos="0 0 0.333" gravcomp="1">
        <inertial mass="4.970684" pos="0.003875 0.002081 -0.04762"
                  fullinertia="0.70337 0.70661 0.0091170 -0.00013900 0.0067720 0.019169"/>
        <!-- joint1 range +/-2.8973 [DS] (class default) -->
        <joint name="joint1"/>
        <geom class="visual" type="cylinder" fromto="0 0 -0.195 0 0 -0.05" size="0.062"/>
        <geom class="visual" type="sphere" pos="0 0 -0.04" size="0.062"/>
        <geom class="visual_dark" type="cylinder" fromto="0 0 -0.198 0 0 -0.188" size="0.063"/>
        <!-- collision [FSC]: capsule centred at z=-0.1915, r 0.06, length 0.283.
             [OURS] its lower end is cut to z=-0.19 (world z=0.143, top of the
             base column) so the link1 capsule does not reach into link0/floor. -->
        <geom class="collision" fromto="0 0 -0.19 0 0 -0.05" size="0.06"/>

        <!-- link2: DH alpha1 = -pi/2 [DH][MEN] -->
        <body name="link2" quat="1 -1 0 0" gravcomp="1">
          <inertial mass="0.646926" pos="-0.003141 -0.02872 0.003495"
                    fullinertia="0.0079620 2.8110e-2 2.5995e-2 -3.925e-3 1.0254e-2 7.04e-4"/>
          <!-- joint2 range +/-1.7628 [DS] -->
          <joint name="joint2" range="-1.7628 1.7628"/>
          <geom class="visual" type="cylinder" fromto="0 0 -0.065 0 0 0.065" size="0.06"/>
          <geom class="visual_dark" type="cylinder" fromto="0 0 0.063 0 0 0.068" size="0.045"/>
          <geom class="visual" type="capsule" fromto="0 -0.02 0 0 -0.19 0" size="0.055"/>
          <!-- collision [FSC]: capsule at origin along z, r 0.06, length 0.12 -->
          <geom class="collision" fromto="0 0 -0.06 0 0 0.06" size="0.06"/>

          <!-- link3: DH d3 = 0.316, alpha2 = +pi/2 [DH][MEN] -->
          <body name="link3" pos="0 -0.316 0" quat="1 1 0 0" gravcomp="1">
            <inertial mass="3.228604" pos="2.7518e-2 3.9252e-2 -6.6502e-2"
                      fullinertia="3.7242e-2 3.6155e-2 1.083e-2 -4.761e-3 -1.1396e-2 -1.2805e-2"/>
            <!-- joint3 range +/-2.8973 [DS] (class default) -->
            <joint name="joint3"/>
            <geom class="visual" type="capsule" fromto="0 0 -0.2 0 0 -0.03" size="0.06"/>
            <geom class="visual" type="capsule" fromto="0 0 -0.02 0.0825 0 0" size="0.055"/>
            <geom class="visual_dark" type="cylinder" fromto="0 0 -0.215 0 0 -0.205" size="0.058"/>
            <!-- collision [FSC]: capsule centred at z=-0.145 along z, r 0.06, length 0.15 -->
            <geom class="collision" fromto="0 0 -0.22 0 0 -0.07" size="0.06"/>

            <!-- link4: DH a3 = 0.0825, alpha3 = +pi/2 [DH][MEN] -->
            <body name="link4" pos="0.0825 0 0" quat="1 1 0 0" gravcomp="1">
              <inertial mass="3.587895" pos="-5.317e-2 1.04419e-1 2.7454e-2"
                        fullinertia="2.5853e-2 1.9552e-2 2.8323e-2 7.796e-3 -1.332e-3 8.641e-3"/>
              <!-- joint4 range [-3.0718, -0.0698] [DS] -->
              <joint name="joint4" range="-3.0718 -0.0698"/>
              <geom class="visual" type="cylinder" fromto="0 0 -0.06 0 0 0.06" size="0.058"/>
              <geom class="visual_dark" type="cylinder" fromto="0 0 0.058 0 0 0.063" size="0.045"/>
              <geom class="visual" type="capsule" fromto="0 0 0 -0.0825 0.1 0" size="0.055"/>
              <!-- collision [FSC]: capsule at origin along z, r 0.06, length 0.12 -->
              <geom class="collision" fromto="0 0 -0.06 0 0 0.06" size="0.06"/>

              <!-- link5: DH a4 = -0.0825, d5 = 0.384, alpha4 = -pi/2 [DH][MEN] -->
              <body name="link5" pos="-0.0825 0.384 0" quat="1 -1 0 0" gravcomp="1">
                <inertial mass="1.225946" pos="-1.1953e-2 4.1065e-2 -3.8437e-2"
                          fullinertia="3.5549e-2 2.9474e-2 8.627e-3 -2.117e-3 -4.037e-3 2.29e-4"/>
                <!-- joint5 range +/-2.8973 [DS] (class default) -->
                <joint name="joint5"/>
                <geom class="visual" type="capsule" fromto="0 0 -0.31 0 0 -0.21" size="0.06"/>
                <geom class="visual" type="capsule" fromto="0 0.01 -0.21 0 0.075 -0.13" size="0.045"/>
                <geom class="visual" type="capsule" fromto="0 0.075 -0.13 0 0.075 -0.04" size="0.035"/>
                <geom class="visual_dark" type="cylinder" fromto="0 0 -0.326 0 0 -0.316" size="0.055"/>
                <!-- collision [FSC]: capsule centred at (0 0 -0.26) along z, r 0.06,
                     length 0.10; capsule centred at (0 0.08 -0.13) along z, r 0.025,
                     length 0.14 -->
                <geom class="collision" fromto="0 0 -0.31 0 0 -0.21" size="0.06"/>
                <geom class="collision" fromto="0 0.08 -0.2 0 0.08 -0.06" size="0.025"/>

                <!-- link6: DH alpha5 = +pi/2 [DH][MEN] -->
                <body name="link6" quat="1 1 0 0" gravcomp="1">
                  <inertial mass="1.666555" pos="6.0149e-2 -1.4117e-2 -1.0517e-2"
                            fullinertia="1.964e-3 4.354e-3 5.433e-3 1.09e-4 -1.158e-3 3.41e-4"/>
                  <!-- joint6 range [-0.0175, 3.7525] [DS] -->
                  <joint name="joint6" range="-0.0175 3.7525"/>
                  <geom class="visual" type="cylinder" fromto="0 0 -0.075 0 0 0.015" size="0.05"/>
                  <geom class="visual_dark" type="cylinder" fromto="0 0 0.013 0 0 0.018" size="0.04"/>
                  <geom class="visual" type="box" pos="0.045 0.02 0" size="0.045 0.045 0.045"
                        material="off_white"/>
                  <geom class="visual" type="cylinder" fromto="0.088 0.066 0 0.088 0.0 0" size="0.05"/>
                  <geom class="visual" type="cylinder" fromto="0.088 0.069 0 0.088 0.064 0" size="0.042"
                        material="light_blue"/>
                  <!-- collision [FSC]: capsule centred at z=-0.03 along z, r 0.05, length 0.08 -->
                  <geom class="collision" fromto="0 0 -0.07 0 0 0.01" size="0.05"/>

                  <!-- link7: DH a6 = 0.088, alpha6 = +pi/2 [DH][MEN] -->
                  <body name="link7" pos="0.088 0 0" quat="1 1 0 0" gravcomp="1">
                    <inertial mass="0.735522" pos="1.0517e-2 -4.252e-3 6.1597e-2"
                              fullinertia="1.2516e-2 1.0027e-2 4.815e-3 -4.28e-4 -1.196e-3 -7.41e-4"/>
                    <!-- joint7 range +/-2.8973 [DS] (class default) -->
                    <joint name="joint7"/>
                    <geom class="visual" type="cylinder" fromto="0 0 -0.01 0 0 0.09" size="0.045"/>
                    <geom class="visual_dark" type="cylinder" fromto="0 0 0.09 0 0 0.107" size="0.032"/>
                    <!-- collision [FSC] (in a frame rotated +pi/4 about z):
                         capsule centred at z=0.01 along z, r 0.04, length 0.14;
                         capsule centred at (0.06 0 0.082) along x, r 0.03, length 0.01.
                         The second one is expressed here in link7's frame:
                         (0.06 cos45, 0.06 sin45) = (0.0424, 0.0424). -->
                    <geom class="collision" fromto="0 0 -0.06 0 0 0.08" size="0.04"/>
                    <geom class="collision" fromto="0.0389 0.0389 0.082 0.0460 0.0460 0.082" size="0.03"/>
                    <!-- flange: DH d_F = 0.107 [DH][MEN] -->
                    <site name="flange" pos="0 0 0.107" size="0.005" group="4"/>

                    <!-- hand: at the flange, rotated -pi/4 about z [MEN] (Menagerie's
                         massless link8 is folded into this pose). Mass 0.73 kg,
                         ipos, diaginertia [MEN]. Fingers are rigid (no joints);
                         their 2 x 0.015 kg [MEN] is neglected [OURS]. -->
                    <body name="hand" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834" gravcomp="1">
                      <inertial mass="0.73" pos="-0.01 0 0.03" diaginertia="0.001 0.0025 0.0017"/>
                      <geom class="visual_dark" type="cylinder" fromto="0 0 0 0 0 0.008" size="0.04"/>
                      <geom class="visual" type="box" pos="0 0 0.034" size="0.03 0.1 0.026"
                            material="off_white"/>
                      <geom class="visual_dark" type="box" pos="0 0.02 0.0834" size="0.01 0.009 0.025"/>
                      <geom class="visual_dark" type="box" pos="0 -0.02 0.0834" size="0.01 0.009 0.025"/>
                      <!-- collision [OURS]: box of the hand + one box for both fingers -->
                      <geom class="collision" type="box" pos="0 0 0.034" size="0.03 0.1 0.026"/>
                      <geom class="collision" type="box" pos="0 0 0.0834" size="0.01 0.03 0.025"/>
                      <!-- Franka's default TCP: 0.1034 m from the flange [DS] -->
                      <site name="tcp" pos="0 0 0.1034" size="0.005" group="4"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <!-- [OURS] no self-collision between adjacent links (MuJoCo already filters
       parent/child pairs; listed explicitly so the intent is visible). Other
       link pairs can still collide with each other and with the floor. -->
  <contact>
    <exclude body1="link0" body2="link1"/>
    <exclude body1="link1" body2="link2"/>
    <exclude body1="link2" body2="link3"/>
    <exclude body1="link3" body2="link4"/>
    <exclude body1="link4" body2="link5"/>
    <exclude body1="link5" body2="link6"/>
    <exclude body1="link6" body2="link7"/>
    <exclude body1="link7" body2="hand"/>
    <!-- [OURS] also link1-link3: Franka's conservative capsules [FSC] for the
         link1 column and the link3 upper arm overlap for |q2| > ~1.4 rad, which
         the real arm reaches without self-collision (q2 limit 1.7628). -->
    <exclude body1="link1" body2="link3"/>
  </contact>

  <actuator>
    <!-- Torque limits [DS]: 87 N*m joints 1-4 (class default), 12 N*m joints 5-7. -->
    <motor class="panda" name="actuator1" joint="joint1"/>
    <motor class="panda" name="actuator2" joint="joint2"/>
    <motor class="panda" name="actuator3" joint="joint3"/>
    <motor class="panda" name="actuator4" joint="joint4"/>
    <motor class="panda" name="actuator5" joint="joint5" ctrlrange="-12 12"/>
    <motor class="panda" name="actuator6" joint="joint6" ctrlrange="-12 12"/>
    <motor class="panda" name="actuator7" joint="joint7" ctrlrange="-12 12"/>
  </actuator>

  <keyframe>
    <!-- [OURS] "ready" pose, the environment's start pose. -->
    <key name="ready" qpos="0 -0.785 0 -2.356 0 1.571 0.785"/>
  </keyframe>
</mujoco>
