<!--
  Unitree A1, written for this repo from the published figures collected in
  docs/robots.md, "A1" (Unitree's robot description and MuJoCo Menagerie's model, as facts).
  Primitive geoms only.

  Collisions: only the four foot spheres collide (with the floor, contype 0 / conaffinity 1
  here against the floor's contype 1 / conaffinity 0). Trunk, hip, thigh and calf geoms are
  visual (contype = conaffinity = 0, group 1); envs/a1_biped.py detects the ground contacts of
  the trunk box and the thigh and calf capsules geometrically from these same shapes (box
  corners, capsule end spheres against the floor height), for Table 1's collision terms and the
  fall, which costs nothing in the solver. The physics needs no more: the front feet are feet
  and touch the ground on four legs; a trunk contact is always a fall and ends the episode, a
  front-leg contact is one once the robot has stood up; other link contacts (a knee on the
  ground while getting up) are penalised by the collision terms, and a link that cannot
  collide gives the robot no support to exploit.

  What each extra colliding geom would cost, measured with benchmarks/a1_env_throughput.py
  (env steps/s, jit(vmap(env.step)), batch 128, random actions and 50 N forces, 2-core CPU
  shared with another job, mujoco/mjx 3.17.0, jax 0.9.2; every hfield pair adds 4 contact
  slots to each MJX step, touching or not):
    feet only (this file)                     16 slots   2,928 env steps/s (2,253 rerun last)
    + trunk box                               20 slots   1,143
    + front thigh and calf capsules           32 slots   1,147
    + 4 calf capsules                         32 slots   1,283
    + trunk, 4 thighs and 4 calves            52 slots     599
  Each extra pair roughly halves the rate, so none is added. (The hip cylinders could not
  collide anyway: MJX has no hfield-cylinder collider.)

  Masses and inertias come from explicit <inertial> elements (the sheet's first column, which
  is Menagerie's), so geom sizes do not change them. The foot's 0.06 kg is part of the calf
  link (0.226 kg with its foot, centre of mass 0.132 m below the knee), as in the sheet.
  Total mass: 4.713 + 4 x (0.696 + 1.013 + 0.226) = 12.453 kg.

  Mirroring (from the sheet): left/right flip the sign of y offsets and y centres of mass;
  rear hips flip the x centre of mass. Thigh and calf links are the same front and rear.

  Actuators are plain torque motors: the PD loop runs in envs/a1_biped.py so that its gains
  can be randomised per episode.
-->
<mujoco model="a1">
  <compiler angle="radian" autolimits="true"/>

  <default>
    <default class="a1">
      <geom contype="0" conaffinity="0" group="1" density="0" rgba="0.2 0.2 0.2 1"/>
      <joint damping="0.01" armature="0.01" frictionloss="0.2"/>
      <default class="hip">
        <joint axis="1 0 0" range="-0.8029 0.8029"/>
        <motor ctrlrange="-33.5 33.5"/>
      </default>
      <default class="thigh">
        <joint axis="0 1 0" range="-1.0472 4.1888"/>
        <motor ctrlrange="-33.5 33.5"/>
      </default>
      <default class="calf">
        <joint axis="0 1 0" range="-2.6965 -0.9163"/>
        <motor ctrlrange="-33.5 33.5"/>
      </default>
      <default class="trunk_geom">
        <geom type="box" size="0.1335 0.097 0.057" rgba="0.9 0.9 0.9 1"/>
      </default>
      <default class="hip_visual">
        <geom type="cylinder" size="0.04 0.04" zaxis="0 1 0" rgba="0.3 0.3 0.3 1"/>
      </default>
      <default class="thigh_geom">
        <!-- from the thigh joint to the knee -->
        <geom type="capsule" size="0.015" fromto="0 0 0 0 0 -0.2"/>
      </default>
      <default class="calf_geom">
        <!-- from the knee to the foot sphere's top (the foot itself is the sphere) -->
        <geom type="capsule" size="0.01" fromto="0 0 0 0 0 -0.18"/>
      </default>
      <default class="foot">
        <geom type="sphere" size="0.02" contype="0" conaffinity="1" condim="3"
              group="0" priority="0" rgba="0.1 0.1 0.1 1"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="trunk" pos="0 0 0.32" childclass="a1">
      <freejoint name="root"/>
      <inertial mass="4.713" pos="0 0.0041 -0.0005"
                fullinertia="0.01585 0.0378 0.04565 -3.66e-5 -6.11e-5 -2.75e-5"/>
      <geom name="trunk" class="trunk_geom"/>
      <site name="imu" pos="0 0 0"/>

      <!-- front right -->
      <body name="FR_hip" pos="0.183 -0.047 0">
        <inertial mass="0.696" pos="-0.0033 -0.0006 0" diaginertia="0.000808 0.000553 0.000469"/>
        <joint name="FR_hip_joint" class="hip"/>
        <geom name="FR_hip" class="hip_visual" pos="0 -0.055 0"/>
        <body name="FR_thigh" pos="0 -0.08505 0">
          <inertial mass="1.013" pos="-0.0032 0.0223 -0.0273" diaginertia="0.00556 0.00514 0.00134"/>
          <joint name="FR_thigh_joint" class="thigh"/>
          <geom name="FR_thigh" class="thigh_geom"/>
          <body name="FR_calf" pos="0 0 -0.2">
            <inertial mass="0.226" pos="0.0047 0 -0.132" diaginertia="0.0034 0.00339 0.0000355"/>
            <joint name="FR_calf_joint" class="calf"/>
            <geom name="FR_calf" class="calf_geom"/>
            <geom name="FR_foot" class="foot" pos="0 0 -0.2"/>
          </body>
        </body>
      </body>
      <!-- front left -->
      <body name="FL_hip" pos="0.183 0.047 0">
        <inertial mass="0.696" pos="-0.0033 0.0006 0" diaginertia="0.000808 0.000553 0.000469"/>
        <joint name="FL_hip_joint" class="hip"/>
        <geom name="FL_hip" class="hip_visual" pos="0 0.055 0"/>
        <body name="FL_thigh" pos="0 0.08505 0">
          <inertial mass="1.013" pos="-0.0032 -0.0223 -0.0273" diaginertia="0.00556 0.00514 0.00134"/>
          <joint name="FL_thigh_joint" class="thigh"/>
          <geom name="FL_thigh" class="thigh_geom"/>
          <body name="FL_calf" pos="0 0 -0.2">
            <inertial mass="0.226" pos="0.0047 0 -0.132" diaginertia="0.0034 0.00339 0.0000355"/>
            <joint name="FL_calf_joint" class="calf"/>
            <geom name="FL_calf" class="calf_geom"/>
            <geom name="FL_foot" class="foot" pos="0 0 -0.2"/>
          </body>
        </body>
      </body>
      <!-- rear right -->
      <body name="RR_hip" pos="-0.183 -0.047 0">
        <inertial mass="0.696" pos="0.0033 -0.0006 0" diaginertia="0.000808 0.000553 0.000469"/>
        <joint name="RR_hip_joint" class="hip"/>
        <geom name="RR_hip" class="hip_visual" pos="0 -0.055 0"/>
        <body name="RR_thigh" pos="0 -0.08505 0">
          <inertial mass="1.013" pos="-0.0032 0.0223 -0.0273" diaginertia="0.00556 0.00514 0.00134"/>
          <joint name="RR_thigh_joint" class="thigh"/>
          <geom name="RR_thigh" class="thigh_geom"/>
          <body name="RR_calf" pos="0 0 -0.2">
            <inertial mass="0.226" pos="0.0047 0 -0.132" diaginertia="0.0034 0.00339 0.0000355"/>
            <joint name="RR_calf_joint" class="calf"/>
            <geom name="RR_calf" class="calf_geom"/>
            <geom name="RR_foot" class="foot" pos="0 0 -0.2"/>
          </body>
        </body>
      </body>
      <!-- rear left -->
      <body name="RL_hip" pos="-0.183 0.047 0">
        <inertial mass="0.696" pos="0.0033 0.0006 0" diaginertia="0.000808 0.000553 0.000469"/>
        <joint name="RL_hip_joint" class="hip"/>
        <geom name="RL_hip" class="hip_visual" pos="0 0.055 0"/>
        <body name="RL_thigh" pos="0 0.08505 0">
          <inertial mass="1.013" pos="-0.0032 -0.0223 -0.0273" diaginertia="0.00556 0.00514 0.00134"/>
          <joint name="RL_thigh_joint" class="thigh"/>
          <geom name="RL_thigh" class="thigh_geom"/>
          <body name="RL_calf" pos="0 0 -0.2">
            <inertial mass="0.226" pos="0.0047 0 -0.132" diaginertia="0.0034 0.00339 0.0000355"/>
            <joint name="RL_calf_joint" class="calf"/>
            <geom name="RL_calf" class="calf_geom"/>
            <geom name="RL_foot" class="foot" pos="0 0 -0.2"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <keyframe>
    <!-- nominal standing pose (legged_gym's A1): hip 0, thigh 0.8 front / 1.0 rear, calf -1.5 -->
    <key name="home" qpos="0 0 0.30 1 0 0 0  0 0.8 -1.5  0 0.8 -1.5  0 1.0 -1.5  0 1.0 -1.5"/>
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
