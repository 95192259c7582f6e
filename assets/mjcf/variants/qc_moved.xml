<!-- A variant of the default floor plan (lcd_factory.xml): the quality-control bay and the defect
     collection point stand in Site B, where the default plan has its south rack row, so an errand
     with a quality-control request crosses the partition (twice for W1). The layout of round 15's
     first runs on a plan no choice has seen (docs/learning.md, docs/scenarios.md).
     Same 6 AMRs and 2 warehouses, so a policy trained on the default plan plays it
     (the scenario option of qmarl evaluate, docs/scenarios.md). -->
<mujoco model="lcd_factory_qc_moved">
  <compiler angle="degree"/>
  <visual>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5"/>
    <global offwidth="1280" offheight="960"/>
  </visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.78 0.79 0.8" rgb2="0.72 0.73 0.74"
             width="300" height="300"/>
    <material name="floor" texture="grid" texrepeat="15 10"/>
  </asset>
  <default>
    <default class="wall"><geom type="box" rgba="0.55 0.57 0.6 1"/></default>
    <default class="machine"><geom type="box" rgba="0.3 0.42 0.55 1"/></default>
    <default class="rack"><geom type="box" rgba="0.65 0.45 0.2 1"/></default>
    <default class="column"><geom type="cylinder" rgba="0.5 0.5 0.5 1"/></default>
    <default class="marking"><geom type="box" contype="0" conaffinity="0" rgba="0.95 0.85 0.1 1"/></default>
    <default class="station"><site type="cylinder" size="0.4 0.005" rgba="0.1 0.8 0.3 0.6"/></default>
  </default>
  <custom>
    <numeric name="n_amrs" data="6"/>
    <numeric name="capacity:W1" data="2000"/>
    <numeric name="capacity:W2" data="2000"/>
    <numeric name="amr_capacity" data="500"/>
    <numeric name="lcd_weight" data="6"/>
    <numeric name="b_max" data="200"/>
    <numeric name="w_load" data="1"/>
    <numeric name="outflow_mean" data="300"/>
    <numeric name="outflow_std" data="50"/>
    <numeric name="tau_qual" data="3"/>
    <numeric name="round_minutes" data="1"/>
    <numeric name="episode_rounds" data="30"/>
    <numeric name="dwell_dock" data="3"/>
    <numeric name="dwell_qc" data="4"/>
    <numeric name="round_timeout" data="600"/>
  </custom>
  <worldbody>
    <light name="sun" pos="0 0 12" dir="0 0 -1" diffuse="0.6 0.6 0.6" castshadow="true"/>
    <geom name="floor" type="plane" size="15 10 0.1" material="floor"/>

    <!-- outer walls and the partition between Site A and Site B (doors at |y| in [3.5, 7.5]) -->
    <geom name="wall_north" class="wall" pos="0 10.1 1" size="15.2 0.1 1"/>
    <geom name="wall_south" class="wall" pos="0 -10.1 1" size="15.2 0.1 1"/>
    <geom name="wall_west" class="wall" pos="-15.1 0 1" size="0.1 10 1"/>
    <geom name="wall_east" class="wall" pos="15.1 0 1" size="0.1 10 1"/>
    <geom name="partition_north" class="wall" pos="0 8.75 1" size="0.15 1.25 1"/>
    <geom name="partition_mid" class="wall" pos="0 0 1" size="0.15 3.5 1"/>
    <geom name="partition_south" class="wall" pos="0 -8.75 1" size="0.15 1.25 1"/>

    <!-- Site A: process machines whose output the AMRs carry -->
    <geom name="tft_array_process" class="machine" pos="-10.5 7 0.9" size="3.5 1.5 0.9"/>
    <geom name="color_filter_process" class="machine" pos="-3.5 7 0.9" size="1.8 1.5 0.9"/>
    <!-- pick-up dock: six drive-through bays facing north under a ceiling-hung loader gantry -->
    <geom name="loader_gantry" type="box" pos="-8 0 2.6" size="4.6 0.3 0.1" contype="0"
          conaffinity="0" rgba="0.3 0.3 0.35 1"/>
    <site name="pickup" class="station" pos="-8 0 0.01" size="0.5 0.005" rgba="0.2 0.5 1 0.6"/>
    <site name="spawn:0" class="station" pos="-11.75 0 0.01" euler="0 0 90"/>
    <site name="spawn:1" class="station" pos="-10.25 0 0.01" euler="0 0 90"/>
    <site name="spawn:2" class="station" pos="-8.75 0 0.01" euler="0 0 90"/>
    <site name="spawn:3" class="station" pos="-7.25 0 0.01" euler="0 0 90"/>
    <site name="spawn:4" class="station" pos="-5.75 0 0.01" euler="0 0 90"/>
    <site name="spawn:5" class="station" pos="-4.25 0 0.01" euler="0 0 90"/>
    <!-- W1: racks along the west wall, dock in front, driven through southward -->
    <geom name="w1_rack_a" class="rack" pos="-14.3 -4.6 1.2" size="0.6 1.6 1.2"/>
    <geom name="w1_rack_b" class="rack" pos="-14.3 -8.2 1.2" size="0.6 1.6 1.2"/>
    <site name="warehouse:W1" class="station" pos="-12.3 -6.4 0.01" euler="0 0 -90"/>
    <geom name="column_a1" class="column" pos="-8 -4.5 1.5" size="0.3 1.5"/>
    <geom name="column_a2" class="column" pos="-8 4 1.5" size="0.3 1.5"/>

    <!-- Site B: cell fabrication and module assembly, warehouse W2 -->
    <geom name="cell_fabrication" class="machine" pos="6 7.4 0.9" size="4 1.2 0.9"/>
    <geom name="module_assembly" class="machine" pos="7 -1.2 0.9" size="2.5 2.2 0.9"/>
    <!-- quality control bay and defect collection point, along Site B's south wall -->
    <geom name="qc_bench" class="machine" pos="6 -8.9 0.5" size="1.6 0.9 0.5" rgba="0.6 0.3 0.5 1"/>
    <site name="qc" class="station" pos="6 -6.9 0.01" euler="0 0 0" rgba="0.8 0.3 0.8 0.6"/>
    <geom name="defect_bin" class="machine" pos="9.7 -8.9 0.4" size="0.8 0.8 0.4" rgba="0.7 0.15 0.15 1"/>
    <site name="defect" class="station" pos="9.5 -6.9 0.01" euler="0 0 0" rgba="0.9 0.2 0.2 0.6"/>
    <geom name="column_b1" class="column" pos="3 3 1.5" size="0.3 1.5"/>
    <geom name="column_b2" class="column" pos="3 -5 1.5" size="0.3 1.5"/>
    <geom name="w2_rack_a" class="rack" pos="14.3 2.4 1.2" size="0.6 1.6 1.2"/>
    <geom name="w2_rack_b" class="rack" pos="14.3 6 1.2" size="0.6 1.6 1.2"/>
    <site name="warehouse:W2" class="station" pos="12.3 4.2 0.01" euler="0 0 90"/>
    <geom name="lane_marking" class="marking" pos="0 -5.5 0.002" size="0.05 2 0.001"/>
  </worldbody>
</mujoco>
