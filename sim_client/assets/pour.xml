<!-- The pouring scene (../shared/docs/toto-pour-sim.md): a Franka Panda made of primitive geoms
     with Franka's modified-DH kinematics and joint limits, position servos, a mug held along
     the flange axis, 12 particles, the target tank and the table. Written by the project; no
     third-party meshes.

     Body frames follow Craig's convention: link i sits at RotX(alpha) TransX(a) TransZ(d) from
     link i-1, i.e. pos = (a, -d sin(alpha), d cos(alpha)) and euler = (alpha, 0, 0), and turns
     about its own z axis.

     Collision groups: the arm is visual only (contype 0, conaffinity 0); the mug, the tank,
     the table and the particles share bit 2, so particles meet the containers and each other
     while the arm cannot snag them. -->
<mujoco model="diffclone_pour">
  <compiler angle="radian" autolimits="true"/>
  <!-- 2 ms steps, 5 per 100 Hz control step. Euler + Newton: fast for 12 free spheres in
       MuJoCo 2.2 (the implicit integrator and elliptic cones are several times slower). -->
  <option timestep="0.002" integrator="Euler" solver="Newton" iterations="30" tolerance="1e-8"/>

  <visual>
    <!-- No shadows, no multisampling: a frame renders in a few ms on a CPU rasterizer. -->
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="640" offheight="480"/>
    <map znear="0.01"/>
  </visual>

  <default>
    <default class="link">
      <geom type="capsule" contype="0" conaffinity="0" density="600" rgba="0.92 0.92 0.94 1"/>
    </default>
    <default class="big_joint">
      <joint damping="100" armature="0.1"/>
      <position kp="870" forcerange="-86 86"/>
    </default>
    <default class="small_joint">
      <joint damping="10" armature="0.05"/>
      <position kp="120" forcerange="-18 18"/>
    </default>
    <default class="container">
      <geom type="box" contype="2" conaffinity="2" condim="3" friction="0.6 0.005 0.0001"/>
    </default>
    <default class="particle">
      <geom type="sphere" size="0.01" contype="2" conaffinity="2" condim="3" density="1000"
            friction="0.4 0.005 0.0001" solref="0.005 1" rgba="0.15 0.45 0.95 1"/>
    </default>
  </default>

  <worldbody>
    <light pos="0 -0.5 2.5" dir="0 0.2 -1" directional="true" castshadow="false"/>
    <camera name="newerview" pos="0 -1.3 2.0" xyaxes="1 0 0 0 0.788 0.616" fovy="45"/>
    <geom name="floor" type="plane" size="3 3 0.1" pos="0 0 0" rgba="0.35 0.35 0.38 1"
          contype="0" conaffinity="0"/>
    <!-- The table is the floor of everything that falls: 5 cm thick, so nothing tunnels. -->
    <geom name="table" class="container" size="0.6 0.6 0.025" pos="0 0 0.5"
          rgba="0.62 0.48 0.34 1"/>

    <!-- Open box 0.15 x 0.15 x 0.06 with 6 mm walls standing on the table; the environment
         moves the body at reset (x in [0.3, 0.5], y in [-0.25, 0.25]). -->
    <body name="tank" pos="0.4 0 0.555">
      <geom name="tank_wall_px" class="container" size="0.003 0.075 0.03" pos="0.072 0 0"
            rgba="0.2 0.7 0.3 1"/>
      <geom name="tank_wall_nx" class="container" size="0.003 0.075 0.03" pos="-0.072 0 0"
            rgba="0.2 0.7 0.3 1"/>
      <geom name="tank_wall_py" class="container" size="0.069 0.003 0.03" pos="0 0.072 0"
            rgba="0.2 0.7 0.3 1"/>
      <geom name="tank_wall_ny" class="container" size="0.069 0.003 0.03" pos="0 -0.072 0"
            rgba="0.2 0.7 0.3 1"/>
    </body>

    <body name="link0" pos="-0.15 0 0.52">
      <geom class="link" type="cylinder" size="0.07 0.06" pos="0 0 0.06"/>
      <body name="link1" pos="0 0 0.333">
        <joint name="joint1" class="big_joint" axis="0 0 1" range="-2.8973 2.8973"/>
        <geom class="link" fromto="0 0 -0.21 0 0 -0.03" size="0.06"/>
        <body name="link2" euler="-1.5707963 0 0">
          <joint name="joint2" class="big_joint" axis="0 0 1" range="-1.7628 1.7628"/>
          <geom class="link" fromto="0 0 0 0 -0.28 0" size="0.06"/>
          <body name="link3" pos="0 -0.316 0" euler="1.5707963 0 0">
            <joint name="joint3" class="big_joint" axis="0 0 1" range="-2.8973 2.8973"/>
            <geom class="link" fromto="0 0 -0.1 0.0825 0 0" size="0.055"/>
            <body name="link4" pos="0.0825 0 0" euler="1.5707963 0 0">
              <joint name="joint4" class="big_joint" axis="0 0 1" range="-3.0718 -0.0698"/>
              <geom class="link" fromto="0 0 0 -0.0825 0.1 0" size="0.055"/>
              <body name="link5" pos="-0.0825 0.384 0" euler="-1.5707963 0 0">
                <joint name="joint5" class="small_joint" axis="0 0 1" range="-2.8973 2.8973"/>
                <geom class="link" fromto="0 0 -0.26 0 0 -0.05" size="0.05"/>
                <body name="link6" euler="1.5707963 0 0">
                  <joint name="joint6" class="small_joint" axis="0 0 1" range="-0.0175 3.7525"/>
                  <geom class="link" fromto="0 0 0 0.088 0 0" size="0.045"/>
                  <body name="link7" pos="0.088 0 0" euler="1.5707963 0 0">
                    <joint name="joint7" class="small_joint" axis="0 0 1" range="-2.8973 2.8973"/>
                    <geom class="link" fromto="0 0 -0.02 0 0 0.09" size="0.04"/>
                    <body name="hand" pos="0 0 0.107" euler="0 0 -0.7853982">
                      <geom class="link" type="box" size="0.02 0.09 0.025" pos="0 0 0.03"/>
                      <geom class="link" type="box" size="0.01 0.01 0.027" pos="0 0.04 0.08"
                            rgba="0.25 0.25 0.27 1"/>
                      <geom class="link" type="box" size="0.01 0.01 0.027" pos="0 -0.04 0.08"
                            rgba="0.25 0.25 0.27 1"/>
                      <!-- The mug, 0.25 m out along the flange axis, opening away from the
                           hand: a 6 x 6 cm cup, 9 cm deep, 2 cm walls and floor so spheres
                           cannot tunnel when the arm moves. -->
                      <body name="mug" pos="0 0 0.25">
                        <site name="mug_centre" pos="0 0 0" size="0.005"/>
                        <geom class="link" fromto="0 0 -0.14 0 0 -0.05" size="0.012"
                              rgba="0.3 0.3 0.32 1"/>
                        <geom name="mug_floor" class="container" size="0.04 0.04 0.01"
                              pos="0 0 -0.04" rgba="0.85 0.3 0.2 1"/>
                        <geom name="mug_wall_px" class="container" size="0.01 0.04 0.045"
                              pos="0.04 0 0.005" rgba="0.85 0.3 0.2 1"/>
                        <geom name="mug_wall_nx" class="container" size="0.01 0.04 0.045"
                              pos="-0.04 0 0.005" rgba="0.85 0.3 0.2 1"/>
                        <geom name="mug_wall_py" class="container" size="0.03 0.01 0.045"
                              pos="0 0.04 0.005" rgba="0.85 0.3 0.2 1"/>
                        <geom name="mug_wall_ny" class="container" size="0.03 0.01 0.045"
                              pos="0 -0.04 0.005" rgba="0.85 0.3 0.2 1"/>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>

    <!-- The particles; the environment places them in the mug at reset. -->
    <body name="particle0" pos="0 0 1"><freejoint/><geom class="particle"/></body>
    <body name="particle1" pos="0 0 1.1"><freejoint/><geom class="particle"/></body>
    <body name="particle2" pos="0 0 1.2"><freejoint/><geom class="particle"/></body>
    <body name="particle3" pos="0 0 1.3"><freejoint/><geom class="particle"/></body>
    <body name="particle4" pos="0 0 1.4"><freejoint/><geom class="particle"/></body>
    <body name="particle5" pos="0 0 1.5"><freejoint/><geom class="particle"/></body>
    <body name="particle6" pos="0 0 1.6"><freejoint/><geom class="particle"/></body>
    <body name="particle7" pos="0 0 1.7"><freejoint/><geom class="particle"/></body>
    <body name="particle8" pos="0 0 1.8"><freejoint/><geom class="particle"/></body>
    <body name="particle9" pos="0 0 1.9"><freejoint/><geom class="particle"/></body>
    <body name="particle10" pos="0 0 2.0"><freejoint/><geom class="particle"/></body>
    <body name="particle11" pos="0 0 2.1"><freejoint/><geom class="particle"/></body>
  </worldbody>

  <actuator>
    <position name="act1" joint="joint1" class="big_joint" ctrlrange="-2.8973 2.8973"/>
    <position name="act2" joint="joint2" class="big_joint" ctrlrange="-1.7628 1.7628"/>
    <position name="act3" joint="joint3" class="big_joint" ctrlrange="-2.8973 2.8973"/>
    <position name="act4" joint="joint4" class="big_joint" ctrlrange="-3.0718 -0.0698"/>
    <position name="act5" joint="joint5" class="small_joint" ctrlrange="-2.8973 2.8973"/>
    <position name="act6" joint="joint6" class="small_joint" ctrlrange="-0.0175 3.7525"/>
    <position name="act7" joint="joint7" class="small_joint" ctrlrange="-2.8973 2.8973"/>
  </actuator>
</mujoco>
