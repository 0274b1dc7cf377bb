<mujoco model="forwarder scene">
  <include file="forwarder.xml"/>

  <option timestep="0.004" integrator="implicitfast" cone="elliptic" impratio="5"/>
  <size memory="8M"/>

  <statistic center="-1 -2 1.5" extent="9"/>

  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <global azimuth="-130" elevation="-25" offwidth="1280" offheight="960"/>
    <quality shadowsize="4096"/>
  </visual>

  <asset>
    <texture type="skybox" builtin="gradient" rgb1="0.6 0.75 0.9" rgb2="0.95 0.97 1" width="512" height="3072"/>
    <texture type="2d" name="groundplane" builtin="checker" mark="edge" rgb1="0.42 0.38 0.3" rgb2="0.38 0.34 0.27" markrgb="0.5 0.5 0.45" width="300" height="300"/>
    <material name="groundplane" texture="groundplane" texuniform="true" texrepeat="2 2" reflectance="0"/>
    <material name="wood" rgba="0.55 0.38 0.2 1"/>
    <material name="lesson_plane" rgba="0.3 0.6 0.9 0.35"/>
  </asset>

  <worldbody>
    <light pos="2 -4 12" dir="-0.2 0.3 -1" directional="true" castshadow="true"/>
    <geom name="ground" type="plane" size="0 0 0.05" material="groundplane" contype="1" conaffinity="0" friction="0.8 0.02 0.002"/>
    <!-- Curriculum plane: carries the log above the ground in the early lessons (paper, sec. III-D). -->
    <body name="lesson_plane" mocap="true" pos="0 0 -1">
      <geom name="lesson_plane" type="box" size="6 6 0.05" pos="0 0 -0.05" material="lesson_plane" mass="0" contype="8" conaffinity="0" friction="0.8 0.02 0.002"/>
    </body>
    <!-- Rolling friction 0.02 m: a log bedded in forest soil does not roll down a 17.6% slope (estimate). -->
    <body name="log" pos="-1 -4 0.08">
      <freejoint name="log"/>
      <geom name="log" type="cylinder" size="0.08 1.5" euler="0 1.5708 0" mass="50" material="wood" contype="4" conaffinity="27" friction="0.7 0.02 0.02" condim="6"/>
    </body>
  </worldbody>
</mujoco>
