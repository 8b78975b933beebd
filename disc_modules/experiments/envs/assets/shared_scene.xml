<!-- Shared scene: the Sawyer of Meta-World, 3 blocks and 3 bowls on one table.
     Loaded from a directory that mirrors Meta-World's assets (see
     disc_modules/experiments/envs/shared_scene.py), so the includes below resolve to
     Meta-World's own robot, table and textures. Bowls are static bodies moved
     at reset; blocks have free joints. -->
<mujoco>
    <include file="../scene/basic_scene.xml"/>
    <include file="../objects/assets/block_dependencies.xml"/>
    <include file="../objects/assets/xyz_base_dependencies.xml"/>

    <default>
        <default class="bowl_wall">
            <geom type="box" contype="1" conaffinity="1" condim="3" friction="1 0.1 0.002"/>
        </default>
    </default>

    <worldbody>
      <include file="../objects/assets/xyz_base.xml"/>

      <body name="obj0" pos="-0.15 0.55 0.02">
          <joint name="obj0joint" type="free" limited="false" damping="0." armature="0."/>
          <inertial pos="0 0 0" mass=".75" diaginertia="8.80012e-04 8.80012e-04 8.80012e-04"/>
          <geom name="objGeom0" type="cylinder" size="0.02 0.02" rgba="0.85 0.1 0.1 1"
                solimp="0.99 0.99 0.01" solref="0.01 1" contype="1" conaffinity="1"
                friction="1 0.1 0.002" condim="4"/>
      </body>
      <body name="obj1" pos="0 0.55 0.02">
          <joint name="obj1joint" type="free" limited="false" damping="0." armature="0."/>
          <inertial pos="0 0 0" mass=".75" diaginertia="8.80012e-04 8.80012e-04 8.80012e-04"/>
          <geom name="objGeom1" type="cylinder" size="0.02 0.02" rgba="0.1 0.7 0.1 1"
                solimp="0.99 0.99 0.01" solref="0.01 1" contype="1" conaffinity="1"
                friction="1 0.1 0.002" condim="4"/>
      </body>
      <body name="obj2" pos="0.15 0.55 0.02">
          <joint name="obj2joint" type="free" limited="false" damping="0." armature="0."/>
          <inertial pos="0 0 0" mass=".75" diaginertia="8.80012e-04 8.80012e-04 8.80012e-04"/>
          <geom name="objGeom2" type="cylinder" size="0.02 0.02" rgba="0.1 0.2 0.9 1"
                solimp="0.99 0.99 0.01" solref="0.01 1" contype="1" conaffinity="1"
                friction="1 0.1 0.002" condim="4"/>
      </body>

      <!-- bowls: inner half-width 0.045, walls 0.005 thick and 0.025 high -->
      <body name="bowl0" pos="-0.15 0.75 0">
          <geom class="bowl_wall" size="0.05 0.05 0.002" pos="0 0 0.002" rgba="0.95 0.8 0.1 1"/>
          <geom class="bowl_wall" size="0.05 0.005 0.0125" pos="0 0.045 0.0125" rgba="0.95 0.8 0.1 1"/>
          <geom class="bowl_wall" size="0.05 0.005 0.0125" pos="0 -0.045 0.0125" rgba="0.95 0.8 0.1 1"/>
          <geom class="bowl_wall" size="0.005 0.05 0.0125" pos="0.045 0 0.0125" rgba="0.95 0.8 0.1 1"/>
          <geom class="bowl_wall" size="0.005 0.05 0.0125" pos="-0.045 0 0.0125" rgba="0.95 0.8 0.1 1"/>
      </body>
      <body name="bowl1" pos="0 0.75 0">
          <geom class="bowl_wall" size="0.05 0.05 0.002" pos="0 0 0.002" rgba="0.55 0.2 0.75 1"/>
          <geom class="bowl_wall" size="0.05 0.005 0.0125" pos="0 0.045 0.0125" rgba="0.55 0.2 0.75 1"/>
          <geom class="bowl_wall" size="0.05 0.005 0.0125" pos="0 -0.045 0.0125" rgba="0.55 0.2 0.75 1"/>
          <geom class="bowl_wall" size="0.005 0.05 0.0125" pos="0.045 0 0.0125" rgba="0.55 0.2 0.75 1"/>
          <geom class="bowl_wall" size="0.005 0.05 0.0125" pos="-0.045 0 0.0125" rgba="0.55 0.2 0.75 1"/>
      </body>
      <body name="bowl2" pos="0.15 0.75 0">
          <geom class="bowl_wall" size="0.05 0.05 0.002" pos="0 0 0.002" rgba="0.92 0.92 0.92 1"/>
          <geom class="bowl_wall" size="0.05 0.005 0.0125" pos="0 0.045 0.0125" rgba="0.92 0.92 0.92 1"/>
          <geom class="bowl_wall" size="0.05 0.005 0.0125" pos="0 -0.045 0.0125" rgba="0.92 0.92 0.92 1"/>
          <geom class="bowl_wall" size="0.005 0.05 0.0125" pos="0.045 0 0.0125" rgba="0.92 0.92 0.92 1"/>
          <geom class="bowl_wall" size="0.005 0.05 0.0125" pos="-0.045 0 0.0125" rgba="0.92 0.92 0.92 1"/>
      </body>

      <site name="goal" pos="0 0.75 0.05" size="0.01" rgba="0 0 0 0"/>
    </worldbody>

    <actuator>
        <position ctrllimited="true" ctrlrange="-1 1" joint="r_close" kp="400" user="1"/>
        <position ctrllimited="true" ctrlrange="-1 1" joint="l_close" kp="400" user="1"/>
    </actuator>
    <equality>
        <weld body1="mocap" body2="hand" solref="0.02 1"></weld>
    </equality>
</mujoco>
