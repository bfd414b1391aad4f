<!-- A push button: a base fixed to the table and a cap on a sprung vertical slide joint.
     The cap rests against the joint's upper limit (springref above it preloads the spring) and
     travels 15 mm down; at full travel it still clears the base by 1 mm, so only the joint limit
     stops it (the base is welded to the world, so parent-child contact filtering does not apply).
     Colours are set per instance in code. Units: metres. -->
<mujoco model="push_button">
  <worldbody>
    <body>
      <body name="object">
        <geom name="base" type="cylinder" size="0.035 0.015" pos="0 0 0.015" group="0"
              rgba="0.3 0.3 0.3 1" friction="1 0.005 0.0001"/>
        <body name="cap" pos="0 0 0.030">
          <joint name="press" type="slide" axis="0 0 1" limited="true" range="-0.015 0"
                 stiffness="80" springref="0.01" damping="3" armature="0.001"/>
          <geom name="stem" type="cylinder" size="0.012 0.008" pos="0 0 0.008" group="1"
                contype="0" conaffinity="0" mass="0.005" rgba="0.8 0.8 0.8 1"/>
          <geom name="cap" type="cylinder" size="0.025 0.009" pos="0 0 0.025" group="0"
                rgba="0.8 0.8 0.8 1" density="500" friction="1 0.005 0.0001"/>
        </body>
      </body>
      <site rgba="0 0 0 0" size="0.005" pos="0 0 0" name="bottom_site"/>
      <site rgba="0 0 0 0" size="0.005" pos="0 0 0.064" name="top_site"/>
      <site rgba="0 0 0 0" size="0.005" pos="0.035 0.035 0" name="horizontal_radius_site"/>
    </body>
  </worldbody>
</mujoco>
