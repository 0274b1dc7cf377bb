<!--
  Six-wheeled forwarder with a hydraulic knuckle-boom crane and rotator grapple.
  After the virtual Xt28 forwarder of Andersson et al. (IROS 2021), sec. III-B.
  Parameters, units and sources: README.md in this folder.

  Frames: the vehicle frame has x forward, y left, z up, origin on the ground under the pillar.
  The crane is built in its own frame (x along the booms) and mounted facing the load bunk (-x).
-->
<mujoco model="forwarder">
  <compiler angle="radian" autolimits="true"/>

  <default>
    <default class="forwarder">
      <geom contype="0" conaffinity="0" group="2" rgba="0.85 0.55 0.1 1"/>
      <!-- Collision bits: 1 vehicle and ground, 2 crane links, 4 log, 8 artificial plane, 16 claws. -->
      <default class="vehicle_col">
        <geom contype="1" conaffinity="0" group="3" rgba="0.2 0.35 0.2 1"/>
      </default>
      <default class="bunk_col">
        <geom contype="1" conaffinity="0" group="3" rgba="0.3 0.3 0.32 1"/>
      </default>
      <default class="crane_col">
        <geom contype="2" conaffinity="1" group="3"/>
      </default>
      <default class="claw_col">
        <geom contype="16" conaffinity="1" group="3" friction="0.9 0.02 0.002" rgba="0.25 0.25 0.27 1"/>
      </default>
      <default class="crane_vis">
        <geom contype="0" conaffinity="0" group="2" mass="0"/>
      </default>
      <default class="cylinder_pivot">
        <joint type="hinge" axis="0 1 0" damping="20"/>
      </default>
      <default class="boom_pivot">
        <joint type="hinge" axis="0 -1 0" damping="200"/>
      </default>
      <default class="swing">
        <!-- Lightly damped: the grapple swings freely (paper, sec. III-B). -->
        <joint type="hinge" damping="100" armature="1"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="vehicle" childclass="forwarder">
      <!-- 16,800 kg machine less the ~2,000 kg crane (paper, sec. III-B). -->
      <inertial pos="0.2 0 1.0" mass="14816" diaginertia="12000 60000 65000"/>
      <geom name="front_frame" class="vehicle_col" type="box" pos="2.4 0 1.1" size="1.6 1.0 0.5"/>
      <geom name="cab" class="vehicle_col" type="box" pos="2.9 0 2.15" size="0.8 0.8 0.55" rgba="0.2 0.35 0.2 0.8"/>
      <geom name="rear_frame" class="vehicle_col" type="box" pos="-2.8 0 1.25" size="3.0 0.7 0.25"/>
      <geom name="wheel_front_left" class="vehicle_col" type="cylinder" pos="2.9 1.3 0.65" size="0.65 0.3" euler="1.5708 0 0" rgba="0.1 0.1 0.1 1"/>
      <geom name="wheel_front_right" class="vehicle_col" type="cylinder" pos="2.9 -1.3 0.65" size="0.65 0.3" euler="1.5708 0 0" rgba="0.1 0.1 0.1 1"/>
      <geom name="wheel_mid_left" class="vehicle_col" type="cylinder" pos="-2.2 1.3 0.65" size="0.65 0.3" euler="1.5708 0 0" rgba="0.1 0.1 0.1 1"/>
      <geom name="wheel_mid_right" class="vehicle_col" type="cylinder" pos="-2.2 -1.3 0.65" size="0.65 0.3" euler="1.5708 0 0" rgba="0.1 0.1 0.1 1"/>
      <geom name="wheel_rear_left" class="vehicle_col" type="cylinder" pos="-4.6 1.3 0.65" size="0.65 0.3" euler="1.5708 0 0" rgba="0.1 0.1 0.1 1"/>
      <geom name="wheel_rear_right" class="vehicle_col" type="cylinder" pos="-4.6 -1.3 0.65" size="0.65 0.3" euler="1.5708 0 0" rgba="0.1 0.1 0.1 1"/>
      <!-- Load bunk: floor, three bolsters with stakes, and a headboard. -->
      <geom name="bunk_floor" class="bunk_col" type="box" pos="-3.4 0 1.55" size="2.2 1.1 0.05"/>
      <geom name="bunk_bolster_front" class="bunk_col" type="box" pos="-1.4 0 1.65" size="0.08 1.3 0.08"/>
      <geom name="bunk_bolster_mid" class="bunk_col" type="box" pos="-3.4 0 1.65" size="0.08 1.3 0.08"/>
      <geom name="bunk_bolster_rear" class="bunk_col" type="box" pos="-5.4 0 1.65" size="0.08 1.3 0.08"/>
      <geom name="bunk_stake_front_left" class="bunk_col" type="box" pos="-1.4 1.25 2.35" size="0.06 0.06 0.7"/>
      <geom name="bunk_stake_front_right" class="bunk_col" type="box" pos="-1.4 -1.25 2.35" size="0.06 0.06 0.7"/>
      <geom name="bunk_stake_mid_left" class="bunk_col" type="box" pos="-3.4 1.25 2.35" size="0.06 0.06 0.7"/>
      <geom name="bunk_stake_mid_right" class="bunk_col" type="box" pos="-3.4 -1.25 2.35" size="0.06 0.06 0.7"/>
      <geom name="bunk_stake_rear_left" class="bunk_col" type="box" pos="-5.4 1.25 2.35" size="0.06 0.06 0.7"/>
      <geom name="bunk_stake_rear_right" class="bunk_col" type="box" pos="-5.4 -1.25 2.35" size="0.06 0.06 0.7"/>
      <geom name="bunk_headboard" class="bunk_col" type="box" pos="-0.9 0 2.2" size="0.05 1.2 0.6"/>

      <!-- Crane, mounted facing the bunk. q1 = 0 points the booms along -x. -->
      <body name="pillar" pos="0.2 0 1.5" euler="0 0 3.14159265">
        <joint name="q1" type="hinge" axis="0 0 1" range="-3.3 3.3" damping="2000" armature="200"/>
        <geom name="pillar_base" class="crane_vis" type="cylinder" pos="0 0 0.1" size="0.4 0.1"/>
        <geom name="pillar_col" class="crane_col" type="cylinder" pos="0 0 0.85" size="0.22 0.75" mass="500" rgba="0.85 0.55 0.1 1"/>
        <site name="lift_cyl_base" pos="0.35 0 0.35" size="0.04"/>

        <!-- Lift cylinder q2: barrel pivots on the pillar, rod end is closed to the inner boom. -->
        <body name="lift_cyl_barrel" pos="0.35 0 0.35" euler="0 -0.81107 0">
          <joint name="lift_cyl_pivot" class="cylinder_pivot"/>
          <geom name="lift_cyl_barrel" type="capsule" fromto="0 0 0 0.85 0 0" size="0.09" mass="40" rgba="0.3 0.3 0.3 1"/>
          <body name="lift_cyl_rod">
            <joint name="q2" type="slide" axis="1 0 0" range="-0.40 1.16" armature="1000"/>
            <geom name="lift_cyl_rod" type="capsule" fromto="0.6 0 0 1.379 0 0" size="0.05" mass="25" rgba="0.8 0.8 0.8 1"/>
            <site name="lift_cyl_end" pos="1.379 0 0" size="0.04"/>
          </body>
        </body>

        <body name="inner_boom" pos="0 0 1.6">
          <joint name="inner_boom_pivot" class="boom_pivot"/>
          <geom name="inner_boom_col" class="crane_col" type="box" pos="1.8 0 0" size="1.9 0.13 0.17" mass="520" rgba="0.85 0.55 0.1 1"/>
          <site name="lift_cyl_mount" pos="1.3 0 -0.25" size="0.04"/>
          <site name="jib_cyl_base" pos="2.0 0 0.30" size="0.04"/>

          <!-- Jib cylinder q3: barrel pivots on the inner boom, rod end is closed to the outer boom's lever. -->
          <body name="jib_cyl_barrel" pos="2.0 0 0.30">
            <joint name="jib_cyl_pivot" class="cylinder_pivot"/>
            <geom name="jib_cyl_barrel" type="capsule" fromto="0 0 0 0.7 0 0" size="0.08" mass="35" rgba="0.3 0.3 0.3 1"/>
            <body name="jib_cyl_rod">
              <joint name="q3" type="slide" axis="1 0 0" range="-0.045 0.995" armature="1000"/>
              <geom name="jib_cyl_rod" type="capsule" fromto="0.5 0 0 1.15 0 0" size="0.045" mass="20" rgba="0.8 0.8 0.8 1"/>
              <site name="jib_cyl_end" pos="1.15 0 0" size="0.04"/>
            </body>
          </body>

          <body name="outer_boom" pos="3.6 0 0">
            <joint name="outer_boom_pivot" class="boom_pivot"/>
            <geom name="outer_boom_lever" class="crane_vis" type="box" pos="-0.25 0 0.17" size="0.25 0.1 0.16"/>
            <geom name="outer_boom_col" class="crane_col" type="box" pos="0.8 0 0" size="1.2 0.11 0.13" mass="330" rgba="0.85 0.55 0.1 1"/>
            <site name="jib_cyl_mount" pos="-0.45 0 0.30" size="0.04"/>

            <body name="telescope">
              <joint name="q4" type="slide" axis="1 0 0" range="0 1.2" damping="500" armature="20"/>
              <geom name="telescope_col" class="crane_col" type="box" pos="1.4 0 0" size="0.8 0.085 0.1" mass="160" rgba="0.9 0.75 0.2 1"/>
              <site name="boom_tip" pos="2.2 0 0" size="0.05"/>

              <!-- Two passive DoF at the boom tip let the grapple hang and swing. -->
              <body name="grapple_link" pos="2.2 0 0">
                <joint name="swing_x" class="swing" axis="1 0 0" range="-1.4 1.4"/>
                <joint name="swing_y" class="swing" axis="0 1 0" range="-3.0 3.0"/>
                <geom name="grapple_link" type="capsule" fromto="0 0 0 0 0 -0.3" size="0.05" mass="20" rgba="0.3 0.3 0.3 1"/>

                <body name="rotator" pos="0 0 -0.3">
                  <joint name="q5" type="hinge" axis="0 0 1" range="-3.2 3.2" damping="20" armature="10"/>
                  <geom name="rotator_col" class="crane_col" type="cylinder" pos="0 0 -0.12" size="0.12 0.12" mass="90" rgba="0.3 0.3 0.3 1"/>

                  <body name="grapple" pos="0 0 -0.34">
                    <geom name="grapple_head_col" class="crane_col" type="box" size="0.22 0.16 0.09" mass="130" rgba="0.25 0.25 0.27 1"/>
                    <site name="grapple_center" pos="0 0 -0.58" size="0.03"/>
                    <!-- Grapple cylinder q6 (0 = closed); both claws follow it through joint equalities. -->
                    <body name="grapple_piston">
                      <joint name="q6" type="slide" axis="0 0 1" range="0 0.2" armature="200"/>
                      <geom name="grapple_piston" type="cylinder" pos="0 0 0.12" size="0.04 0.08" mass="6" rgba="0.8 0.8 0.8 1"/>
                    </body>
                    <body name="claw_right" pos="0 0.1 -0.08">
                      <joint name="claw_right" type="hinge" axis="1 0 0" range="-0.05 1.25" armature="1"/>
                      <geom name="claw_right_a1" class="claw_col" type="capsule" fromto="0.13 0 0 0.13 0.28 -0.30" size="0.035" mass="9"/>
                      <geom name="claw_right_a2" class="claw_col" type="capsule" fromto="0.13 0.28 -0.30 0.13 0.14 -0.60" size="0.035" mass="9"/>
                      <geom name="claw_right_a3" class="claw_col" type="capsule" fromto="0.13 0.14 -0.60 0.13 -0.15 -0.68" size="0.035" mass="9"/>
                      <geom name="claw_right_b1" class="claw_col" type="capsule" fromto="-0.13 0 0 -0.13 0.28 -0.30" size="0.035" mass="9"/>
                      <geom name="claw_right_b2" class="claw_col" type="capsule" fromto="-0.13 0.28 -0.30 -0.13 0.14 -0.60" size="0.035" mass="9"/>
                      <geom name="claw_right_b3" class="claw_col" type="capsule" fromto="-0.13 0.14 -0.60 -0.13 -0.15 -0.68" size="0.035" mass="9"/>
                      <site name="claw_right_tip" pos="0 -0.15 -0.68" size="0.02"/>
                      <geom name="claw_right_web" class="crane_vis" type="capsule" fromto="-0.13 0.2 -0.45 0.13 0.2 -0.45" size="0.03"/>
                    </body>
                    <body name="claw_left" pos="0 -0.1 -0.08">
                      <joint name="claw_left" type="hinge" axis="-1 0 0" range="-0.05 1.25" armature="1"/>
                      <geom name="claw_left_a1" class="claw_col" type="capsule" fromto="0.05 0 0 0.05 -0.28 -0.30" size="0.035" mass="9"/>
                      <geom name="claw_left_a2" class="claw_col" type="capsule" fromto="0.05 -0.28 -0.30 0.05 -0.14 -0.60" size="0.035" mass="9"/>
                      <geom name="claw_left_a3" class="claw_col" type="capsule" fromto="0.05 -0.14 -0.60 0.05 0.15 -0.68" size="0.035" mass="9"/>
                      <geom name="claw_left_b1" class="claw_col" type="capsule" fromto="-0.05 0 0 -0.05 -0.28 -0.30" size="0.035" mass="9"/>
                      <geom name="claw_left_b2" class="claw_col" type="capsule" fromto="-0.05 -0.28 -0.30 -0.05 -0.14 -0.60" size="0.035" mass="9"/>
                      <geom name="claw_left_b3" class="claw_col" type="capsule" fromto="-0.05 -0.14 -0.60 -0.05 0.15 -0.68" size="0.035" mass="9"/>
                      <site name="claw_left_tip" pos="0 0.15 -0.68" size="0.02"/>
                      <geom name="claw_left_web" class="crane_vis" type="capsule" fromto="-0.05 -0.2 -0.45 0.05 -0.2 -0.45" size="0.03"/>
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

  <contact>
    <exclude body1="vehicle" body2="pillar"/>
  </contact>

  <equality>
    <!-- Closed kinematic loops of the two boom cylinders (anchor in the rod frame). -->
    <connect name="lift_cyl_loop" body1="lift_cyl_rod" body2="inner_boom" anchor="1.379 0 0" solref="0.008 1"/>
    <connect name="jib_cyl_loop" body1="jib_cyl_rod" body2="outer_boom" anchor="1.15 0 0" solref="0.008 1"/>
    <!-- The grapple cylinder drives both claws symmetrically: claw angle = 6.0 rad/m x q6. -->
    <joint name="claw_right_drive" joint1="claw_right" joint2="q6" polycoef="0 6.0 0 0 0" solref="0.008 1"/>
    <joint name="claw_left_drive" joint1="claw_left" joint2="q6" polycoef="0 6.0 0 0 0" solref="0.008 1"/>
  </equality>

  <actuator>
    <!-- Velocity-controlled hydraulic motors: integrated velocity target, servo within a force limit. -->
    <intvelocity name="q1" joint="q1" kp="4e5" kv="4e4" ctrlrange="-0.6 0.6" actrange="-3.45 3.45" forcerange="-45000 45000"/>
    <intvelocity name="q2" joint="q2" kp="6e6" kv="3e5" ctrlrange="-0.25 0.25" actrange="-0.46 1.22" forcerange="-150000 150000"/>
    <intvelocity name="q3" joint="q3" kp="6e6" kv="3e5" ctrlrange="-0.3 0.3" actrange="-0.115 1.065" forcerange="-200000 200000"/>
    <intvelocity name="q4" joint="q4" kp="1e6" kv="5e4" ctrlrange="-0.5 0.5" actrange="-0.05 1.25" forcerange="-40000 40000"/>
    <intvelocity name="q5" joint="q5" kp="5e4" kv="3e3" ctrlrange="-1.5 1.5" actrange="-3.3 3.3" forcerange="-4000 4000"/>
    <intvelocity name="q6" joint="q6" kp="2e6" kv="5e4" ctrlrange="-0.2 0.2" actrange="-0.035 0.235" forcerange="-60000 60000"/>
  </actuator>
</mujoco>
