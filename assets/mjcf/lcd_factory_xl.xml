<!-- A larger LCD plant: M = 3 warehouses, N = 12 AMRs in a 40 m x 24 m hall.
     The pick-up dock has two rows of twelve drive-through bays (24 spawn poses) facing away from a shared middle
     aisle; W1 sits in the north-west, W2 on the east wall and W3 in the south-east, with QC and
     the defect point in the south. Same station convention as lcd_factory.xml. -->
<mujoco model="lcd_factory_xl">
  <compiler angle="degree"/>
  <visual>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5"/>
    <global offwidth="1280" offheight="960"/>
  </visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.8 0.78 0.74" rgb2="0.74 0.72 0.68"
             width="300" height="300"/>
    <material name="floor" texture="grid" texrepeat="20 12"/>
  </asset>
  <default>
    <default class="wall"><geom type="box" rgba="0.55 0.57 0.6 1"/></default>
    <default class="machine"><geom type="box" rgba="0.35 0.45 0.35 1"/></default>
    <default class="rack"><geom type="box" rgba="0.65 0.45 0.2 1"/></default>
    <default class="column"><geom type="cylinder" rgba="0.5 0.5 0.5 1"/></default>
    <default class="station"><site type="cylinder" size="0.4 0.005" rgba="0.1 0.8 0.3 0.6"/></default>
  </default>
  <custom>
    <numeric name="n_amrs" data="12"/>
    <numeric name="capacity:W1" data="2000"/>
    <numeric name="capacity:W2" data="2500"/>
    <numeric name="capacity:W3" data="1500"/>
    <numeric name="outflow_mean" data="400"/>
    <numeric name="outflow_std" data="60"/>
    <numeric name="dwell_dock" data="3"/>
    <numeric name="dwell_qc" data="4"/>
    <numeric name="round_timeout" data="900"/>
    <!-- at most 3 AMRs bound for one dock at once (the occupant and the two its approach holds):
         more wait in their bays, so the QC bay's queue never stands in the aisle beside it -->
    <numeric name="queue_cap" data="3"/>
  </custom>
  <worldbody>
    <light name="sun" pos="0 0 14" dir="0 0 -1" diffuse="0.6 0.6 0.6" castshadow="true"/>
    <geom name="floor" type="plane" size="20 12 0.1" material="floor"/>
    <geom name="wall_north" class="wall" pos="0 12.1 1" size="20.2 0.1 1"/>
    <geom name="wall_south" class="wall" pos="0 -12.1 1" size="20.2 0.1 1"/>
    <geom name="wall_west" class="wall" pos="-20.1 0 1" size="0.1 12 1"/>
    <geom name="wall_east" class="wall" pos="20.1 0 1" size="0.1 12 1"/>

    <!-- process machines feeding the pick-up dock -->
    <geom name="tft_line_north" class="machine" pos="-13 9.5 0.9" size="5 1.2 0.9"/>
    <geom name="cf_line_south" class="machine" pos="-13 -9.5 0.9" size="5 1.2 0.9"/>
    <site name="pickup" class="station" pos="-13.25 0 0.01" size="0.5 0.005" rgba="0.2 0.5 1 0.6"/>
    <!-- 24 bays: AMRs 0-11 in the north row, 12-23 in the south row (12 in use by default) -->
    <site name="spawn:0" class="station" pos="-17.00 3 0.01" euler="0 0 90"/>
    <site name="spawn:1" class="station" pos="-15.50 3 0.01" euler="0 0 90"/>
    <site name="spawn:2" class="station" pos="-14.00 3 0.01" euler="0 0 90"/>
    <site name="spawn:3" class="station" pos="-12.50 3 0.01" euler="0 0 90"/>
    <site name="spawn:4" class="station" pos="-11.00 3 0.01" euler="0 0 90"/>
    <site name="spawn:5" class="station" pos="-9.50 3 0.01" euler="0 0 90"/>
    <site name="spawn:6" class="station" pos="-8.00 3 0.01" euler="0 0 90"/>
    <site name="spawn:7" class="station" pos="-6.50 3 0.01" euler="0 0 90"/>
    <site name="spawn:8" class="station" pos="-5.00 3 0.01" euler="0 0 90"/>
    <site name="spawn:9" class="station" pos="-3.50 3 0.01" euler="0 0 90"/>
    <site name="spawn:10" class="station" pos="-2.00 3 0.01" euler="0 0 90"/>
    <site name="spawn:11" class="station" pos="-0.50 3 0.01" euler="0 0 90"/>
    <site name="spawn:12" class="station" pos="-17.00 -3 0.01" euler="0 0 -90"/>
    <site name="spawn:13" class="station" pos="-15.50 -3 0.01" euler="0 0 -90"/>
    <site name="spawn:14" class="station" pos="-14.00 -3 0.01" euler="0 0 -90"/>
    <site name="spawn:15" class="station" pos="-12.50 -3 0.01" euler="0 0 -90"/>
    <site name="spawn:16" class="station" pos="-11.00 -3 0.01" euler="0 0 -90"/>
    <site name="spawn:17" class="station" pos="-9.50 -3 0.01" euler="0 0 -90"/>
    <site name="spawn:18" class="station" pos="-8.00 -3 0.01" euler="0 0 -90"/>
    <site name="spawn:19" class="station" pos="-6.50 -3 0.01" euler="0 0 -90"/>
    <site name="spawn:20" class="station" pos="-5.00 -3 0.01" euler="0 0 -90"/>
    <site name="spawn:21" class="station" pos="-3.50 -3 0.01" euler="0 0 -90"/>
    <site name="spawn:22" class="station" pos="-2.00 -3 0.01" euler="0 0 -90"/>
    <site name="spawn:23" class="station" pos="-0.50 -3 0.01" euler="0 0 -90"/>
    <!-- W1: north-west racks, driven through westward -->
    <geom name="w1_rack" class="rack" pos="-2 10.9 1.2" size="3 0.6 1.2"/>
    <site name="warehouse:W1" class="station" pos="-2 8.6 0.01" euler="0 0 180"/>
    <!-- central cell fabrication and module assembly blocks with columns -->
    <geom name="cell_fab" class="machine" pos="4 3 0.9" size="3 2 0.9"/>
    <geom name="module_asm" class="machine" pos="4 -4 0.9" size="3 1.6 0.9"/>
    <geom name="column_1" class="column" pos="-4 0 1.5" size="0.3 1.5"/>
    <geom name="column_2" class="column" pos="11 6 1.5" size="0.3 1.5"/>
    <geom name="column_3" class="column" pos="11 -6 1.5" size="0.3 1.5"/>
    <!-- W2: east wall racks, driven through northward -->
    <geom name="w2_rack_a" class="rack" pos="19.3 1.8 1.2" size="0.6 1.6 1.2"/>
    <geom name="w2_rack_b" class="rack" pos="19.3 -1.8 1.2" size="0.6 1.6 1.2"/>
    <site name="warehouse:W2" class="station" pos="17.3 0 0.01" euler="0 0 90"/>
    <!-- W3: south-east racks, driven through eastward -->
    <geom name="w3_rack" class="rack" pos="14 -10.9 1.2" size="3 0.6 1.2"/>
    <site name="warehouse:W3" class="station" pos="14 -8.6 0.01" euler="0 0 0"/>
    <!-- quality control and defects, south-centre -->
    <geom name="qc_bench" class="machine" pos="1 -10.9 0.5" size="1.6 0.7 0.5" rgba="0.6 0.3 0.5 1"/>
    <site name="qc" class="station" pos="1 -8.9 0.01" euler="0 0 0" rgba="0.8 0.3 0.8 0.6"/>
    <geom name="defect_bin" class="machine" pos="5.5 -10.9 0.4" size="0.8 0.7 0.4" rgba="0.7 0.15 0.15 1"/>
    <site name="defect" class="station" pos="5.5 -8.9 0.01" euler="0 0 0" rgba="0.9 0.2 0.2 0.6"/>
  </worldbody>
</mujoco>
