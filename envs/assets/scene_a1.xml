<!--
  The A1 on a height-field floor, as the Aliengo's scene: the floor is always an hfield; the
  biped task uses a flat one (all zeros, envs/terrain.py's flat_heightfield). MJX collides
  hfields with spheres, boxes and capsules; the feet are spheres.

  Solver settings are chosen for MJX on a CPU: few iterations, pyramidal cones, implicitfast.
  Sim dt 0.005 s; the env runs 4 substeps per policy step (50 Hz), as the paper's lab does.
  The floor has priority 1, so its friction and solref alone set every foot contact: that is
  what domain randomisation varies per episode (envs/randomisation.py, whose restitution table
  was measured with the Aliengo's 0.0265 m foot sphere; the A1's is 0.02 m).
  The same settings as scene_aliengo.xml, so that both robots share envs/randomisation.py.
-->
<mujoco model="a1 scene">
  <include file="a1.xml"/>

  <option timestep="0.005" iterations="4" ls_iterations="8" integrator="implicitfast"
          cone="pyramidal"/>

  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <global azimuth="120" elevation="-20" offwidth="1280" offheight="720"/>
  </visual>

  <asset>
    <texture type="2d" name="groundplane" builtin="checker" mark="edge" rgb1="0.2 0.3 0.4"
             rgb2="0.1 0.2 0.3" markrgb="0.8 0.8 0.8" width="300" height="300"/>
    <material name="groundplane" texture="groundplane" texuniform="true" texrepeat="5 5"
              reflectance="0.1"/>
    <!-- size: x half-extent, y half-extent, elevation scale, base depth (m) -->
    <hfield name="terrain" nrow="21" ncol="21" size="50 50 1 0.5"/>
  </asset>

  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="hfield" hfield="terrain" material="groundplane" contype="1"
          conaffinity="0" condim="3" priority="1" friction="1 0.005 0.0001"/>
  </worldbody>
</mujoco>
