<!-- A differential-drive autonomous mobile robot (AMR), about 0.9 m x 0.6 m, top speed 1.5 m/s.
     Frame: x forward, y left, z up; the origin is on the floor between the two driven wheels.
     Collision uses primitives only. contype/conaffinity bits: 1 = floor contact (wheels, casters),
     2 = bodies that must not touch (chassis vs. obstacles and other robots). The factory composer
     (factory3d/rounds/compose.py) attaches N copies, each in its own namespace, and for the `planar`
     drive model swaps the free joint for planar slide/slide/hinge joints. -->
<mujoco model="amr">
  <default>
    <default class="amr_wheel">
      <!-- the wheel touches the floor through a sphere of its radius: one smooth contact point;
           the cylinder is what you see -->
      <geom type="sphere" size="0.09" rgba="0.12 0.12 0.12 0" contype="1" conaffinity="1"
            friction="1.2 0.01 0.001" condim="3" density="600"/>
      <joint type="hinge" axis="0 1 0" damping="0.02"/>
      <default class="amr_wheel_visual">
        <geom type="cylinder" size="0.09 0.025" rgba="0.12 0.12 0.12 1" contype="0"
              conaffinity="0" mass="0.001"/>
      </default>
    </default>
    <default class="amr_caster">
      <geom type="sphere" size="0.04" rgba="0.3 0.3 0.3 1" contype="1" conaffinity="1"
            condim="1" density="800"/>
    </default>
  </default>
  <worldbody>
    <body name="base" pos="0 0 0">
      <geom name="chassis" type="box" pos="0 0 0.19" size="0.45 0.3 0.11" rgba="0.95 0.55 0.1 1"
            contype="2" conaffinity="2" density="260"/>
      <geom name="deck" type="box" pos="0 0 0.31" size="0.4 0.26 0.01" rgba="0.25 0.25 0.28 1"
            contype="0" conaffinity="0" mass="0.001"/>
      <geom name="bumper" type="box" pos="0.455 0 0.14" size="0.01 0.28 0.04"
            rgba="0.1 0.1 0.1 1" contype="0" conaffinity="0" mass="0.001"/>
      <geom name="lidar" type="cylinder" pos="0.33 0 0.345" size="0.045 0.025"
            rgba="0.1 0.1 0.12 1" contype="0" conaffinity="0" mass="0.001"/>
      <geom name="cargo" type="box" pos="0 0 0.33" size="0.3 0.2 0.01" rgba="0.35 0.65 0.95 1"
            contype="0" conaffinity="0" mass="0.001"/>
      <site name="center" pos="0 0 0.2" size="0.02"/>
      <body name="wheel_left" pos="0 0.255 0.09" quat="0.7071068 -0.7071068 0 0">
        <joint name="wheel_left" class="amr_wheel" axis="0 0 1"/>
        <geom class="amr_wheel"/>
        <geom class="amr_wheel_visual"/>
      </body>
      <body name="wheel_right" pos="0 -0.255 0.09" quat="0.7071068 -0.7071068 0 0">
        <joint name="wheel_right" class="amr_wheel" axis="0 0 1"/>
        <geom class="amr_wheel"/>
        <geom class="amr_wheel_visual"/>
      </body>
      <geom name="caster_front" class="amr_caster" pos="0.36 0 0.056"/>
      <geom name="caster_back" class="amr_caster" pos="-0.36 0 0.056"/>
    </body>
  </worldbody>
  <actuator>
    <velocity name="wheel_left" joint="wheel_left" kv="25" forcerange="-20 20" forcelimited="true"/>
    <velocity name="wheel_right" joint="wheel_right" kv="25" forcerange="-20 20" forcelimited="true"/>
  </actuator>
  <custom>
    <!-- drive geometry read by the controller -->
    <numeric name="wheel_radius" data="0.09"/>
    <numeric name="wheel_base" data="0.51"/>
    <numeric name="max_speed" data="1.5"/>
    <numeric name="footprint_half" data="0.45 0.3"/>
  </custom>
</mujoco>
