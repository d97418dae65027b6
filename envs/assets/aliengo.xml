<!--
  Unitree Aliengo, written for this repo from the published figures collected in
  docs/robots.md, "Aliengo" (Unitree's robot description, BSD-3). Primitive geoms only.

  Collisions: only the four foot spheres collide (with the floor, contype 0 / conaffinity 1
  here against the floor's contype 1 / conaffinity 0). Trunk, hip, thigh and calf geoms are
  visual (contype = conaffinity = 0, group 1); envs/aliengo.py detects their ground contacts
  geometrically from these same boxes, which costs nothing in the solver.

  Masses and inertias come from explicit <inertial> elements, so geom sizes do not change
  them. Total mass: 11.041 + 4 x (1.993 + 0.639 + 0.207 + 0.06) = 22.637 kg.

  Mirroring (from the sheet): right legs flip the sign of y offsets and of ixy / iyz. Rear
  hips flip x offsets and ixy / ixz. Thigh and calf links are the same link front and rear
  (they pitch about y the same way), as in Unitree's description.

  Actuators are plain torque motors: the PD loop runs in envs/aliengo.py so that its gains
  can be randomised per episode.
-->
<mujoco model="aliengo">
  <compiler angle="radian" autolimits="true"/>

  <default>
    <default class="aliengo">
      <geom contype="0" conaffinity="0" group="1" density="0" rgba="0.2 0.2 0.2 1"/>
      <joint damping="0.01" armature="0.01" frictionloss="0.2"/>
      <default class="hip">
        <joint axis="1 0 0" range="-1.2217 1.2217"/>
        <motor ctrlrange="-35.278 35.278"/>
      </default>
      <default class="thigh">
        <joint axis="0 1 0" range="-2.094 4.189"/>
        <motor ctrlrange="-35.278 35.278"/>
      </default>
      <default class="calf">
        <joint axis="0 1 0" range="-2.775 -0.646"/>
        <motor ctrlrange="-44.4 44.4"/>
      </default>
      <default class="trunk_visual">
        <geom type="box" size="0.3235 0.075 0.056" rgba="0.9 0.9 0.9 1"/>
      </default>
      <default class="hip_visual">
        <geom type="cylinder" size="0.046 0.0209" zaxis="0 1 0" rgba="0.3 0.3 0.3 1"/>
      </default>
      <default class="thigh_visual">
        <geom type="box" size="0.0215 0.0187 0.125" pos="0 0 -0.125"/>
      </default>
      <default class="calf_visual">
        <geom type="box" size="0.008 0.0104 0.125" pos="0 0 -0.125"/>
      </default>
      <default class="foot">
        <geom type="sphere" size="0.0265" contype="0" conaffinity="1" condim="3"
              group="0" priority="0" rgba="0.1 0.1 0.1 1"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="trunk" pos="0 0 0.42" childclass="aliengo">
      <freejoint name="root"/>
      <inertial mass="11.041" pos="0.0085 0.0040 -0.0008"
                fullinertia="0.0509 0.6404 0.6566 -0.00045 0.00049 0.00005"/>
      <geom name="trunk" class="trunk_visual"/>
      <site name="imu" pos="0 0 0"/>

      <!-- front right -->
      <body name="FR_hip" pos="0.2407 -0.051 0">
        <inertial mass="1.993" pos="-0.0222 -0.0151 0"
                  fullinertia="0.00290 0.00491 0.00559 0.00007 0 0"/>
        <joint name="FR_hip_joint" class="hip"/>
        <geom class="hip_visual" pos="0 -0.083 0"/>
        <body name="FR_thigh" pos="0 -0.083 0">
          <inertial mass="0.639" pos="-0.0056 0.0039 -0.0482"
                    fullinertia="0.00567 0.00585 0.00037 0 0.00049 -0.00001"/>
          <joint name="FR_thigh_joint" class="thigh"/>
          <geom name="FR_thigh" class="thigh_visual"/>
          <body name="FR_calf" pos="0 0 -0.25">
            <inertial mass="0.207" pos="0.0028 -0.0001 -0.1425"
                      fullinertia="0.00634 0.00636 0.00004 0 -0.00009 0"/>
            <joint name="FR_calf_joint" class="calf"/>
            <geom name="FR_calf" class="calf_visual"/>
            <body name="FR_foot" pos="0 0 -0.25">
              <inertial mass="0.06" pos="0 0 0" diaginertia="1.6854e-5 1.6854e-5 1.6854e-5"/>
              <geom name="FR_foot" class="foot"/>
            </body>
          </body>
        </body>
      </body>

      <!-- front left -->
      <body name="FL_hip" pos="0.2407 0.051 0">
        <inertial mass="1.993" pos="-0.0222 0.0151 0"
                  fullinertia="0.00290 0.00491 0.00559 -0.00007 0 0"/>
        <joint name="FL_hip_joint" class="hip"/>
        <geom class="hip_visual" pos="0 0.083 0"/>
        <body name="FL_thigh" pos="0 0.083 0">
          <inertial mass="0.639" pos="-0.0056 -0.0039 -0.0482"
                    fullinertia="0.00567 0.00585 0.00037 0 0.00049 0.00001"/>
          <joint name="FL_thigh_joint" class="thigh"/>
          <geom name="FL_thigh" class="thigh_visual"/>
          <body name="FL_calf" pos="0 0 -0.25">
            <inertial mass="0.207" pos="0.0028 0.0001 -0.1425"
                      fullinertia="0.00634 0.00636 0.00004 0 -0.00009 0"/>
            <joint name="FL_calf_joint" class="calf"/>
            <geom name="FL_calf" class="calf_visual"/>
            <body name="FL_foot" pos="0 0 -0.25">
              <inertial mass="0.06" pos="0 0 0" diaginertia="1.6854e-5 1.6854e-5 1.6854e-5"/>
              <geom name="FL_foot" class="foot"/>
            </body>
          </body>
        </body>
      </body>

      <!-- rear right -->
      <body name="RR_hip" pos="-0.2407 -0.051 0">
        <inertial mass="1.993" pos="0.0222 -0.0151 0"
                  fullinertia="0.00290 0.00491 0.00559 -0.00007 0 0"/>
        <joint name="RR_hip_joint" class="hip"/>
        <geom class="hip_visual" pos="0 -0.083 0"/>
        <body name="RR_thigh" pos="0 -0.083 0">
          <inertial mass="0.639" pos="-0.0056 0.0039 -0.0482"
                    fullinertia="0.00567 0.00585 0.00037 0 0.00049 -0.00001"/>
          <joint name="RR_thigh_joint" class="thigh"/>
          <geom name="RR_thigh" class="thigh_visual"/>
          <body name="RR_calf" pos="0 0 -0.25">
            <inertial mass="0.207" pos="0.0028 -0.0001 -0.1425"
                      fullinertia="0.00634 0.00636 0.00004 0 -0.00009 0"/>
            <joint name="RR_calf_joint" class="calf"/>
            <geom name="RR_calf" class="calf_visual"/>
            <body name="RR_foot" pos="0 0 -0.25">
              <inertial mass="0.06" pos="0 0 0" diaginertia="1.6854e-5 1.6854e-5 1.6854e-5"/>
              <geom name="RR_foot" class="foot"/>
            </body>
          </body>
        </body>
      </body>

      <!-- rear left -->
      <body name="RL_hip" pos="-0.2407 0.051 0">
        <inertial mass="1.993" pos="0.0222 0.0151 0"
                  fullinertia="0.00290 0.00491 0.00559 0.00007 0 0"/>
        <joint name="RL_hip_joint" class="hip"/>
        <geom class="hip_visual" pos="0 0.083 0"/>
        <body name="RL_thigh" pos="0 0.083 0">
          <inertial mass="0.639" pos="-0.0056 -0.0039 -0.0482"
                    fullinertia="0.00567 0.00585 0.00037 0 0.00049 0.00001"/>
          <joint name="RL_thigh_joint" class="thigh"/>
          <geom name="RL_thigh" class="thigh_visual"/>
          <body name="RL_calf" pos="0 0 -0.25">
            <inertial mass="0.207" pos="0.0028 0.0001 -0.1425"
                      fullinertia="0.00634 0.00636 0.00004 0 -0.00009 0"/>
            <joint name="RL_calf_joint" class="calf"/>
            <geom name="RL_calf" class="calf_visual"/>
            <body name="RL_foot" pos="0 0 -0.25">
              <inertial mass="0.06" pos="0 0 0" diaginertia="1.6854e-5 1.6854e-5 1.6854e-5"/>
              <geom name="RL_foot" class="foot"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <keyframe>
    <!-- nominal standing pose: hip 0, thigh 0.8 front / 1.0 rear, calf -1.5 -->
    <key name="home" qpos="0 0 0.36 1 0 0 0  0 0.8 -1.5  0 0.8 -1.5  0 1.0 -1.5  0 1.0 -1.5"/>
  </keyframe>

  <actuator>
    <motor name="FR_hip" joint="FR_hip_joint" class="hip"/>
    <motor name="FR_thigh" joint="FR_thigh_joint" class="thigh"/>
    <motor name="FR_calf" joint="FR_calf_joint" class="calf"/>
    <motor name="FL_hip" joint="FL_hip_joint" class="hip"/>
    <motor name="FL_thigh" joint="FL_thigh_joint" class="thigh"/>
    <motor name="FL_calf" joint="FL_calf_joint" class="calf"/>
    <motor name="RR_hip" joint="RR_hip_joint" class="hip"/>
    <motor name="RR_thigh" joint="RR_thigh_joint" class="thigh"/>
    <motor name="RR_calf" joint="RR_calf_joint" class="calf"/>
    <motor name="RL_hip" joint="RL_hip_joint" class="hip"/>
    <motor name="RL_thigh" joint="RL_thigh_joint" class="thigh"/>
    <motor name="RL_calf" joint="RL_calf_joint" class="calf"/>
  </actuator>
</mujoco>
