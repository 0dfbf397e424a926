<!--
  The Nigel car on a flat floor. Open it with:  python -m mujoco.viewer --mjcf models/scene.xml
  The floor's friction equals the tire's (MuJoCo uses the larger of the two in a contact).
-->
<mujoco model="nigel_scene">
  <include file="nigel.xml"/>

  <visual>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.6 0.6 0.6"/>
    <global azimuth="120" elevation="-25"/>
  </visual>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.55 0.55 0.55" rgb2="0.45 0.45 0.45"
             width="512" height="512"/>
    <material name="floor_grid" texture="grid" texrepeat="20 20" reflectance="0.05"/>
  </asset>

  <worldbody>
    <light name="sun" pos="0 0 4" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="20 20 0.1" material="floor_grid" friction="0.4 0.002 0"
          condim="4"/>
    <camera name="chase" mode="trackcom" pos="-0.8 -0.8 0.6" xyaxes="1 -1 0 0.4 0.4 1"/>
  </worldbody>
</mujoco>
