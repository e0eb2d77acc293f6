<!-- wbmpc humanoid: an MIT-Humanoid-like robot for the wbmpc stack.
  Physical figures (masses, centres of mass, inertias, joint placements, axes, effort and velocity
  limits) follow the public MIT Humanoid description; see shared/robot/README.md for the choices
  made here (joint ranges, armature, folded contact/hand bodies, nominal foot inertia).
  Loaded by MuJoCo (the plant) and by Pinocchio (the planner) from this one file.
  Actuators realise the motor PD law of eq. (15), tau = tau_ff + Kp (q_des - q) + Kd (qd_des - qd), inside
  every mj_step: gain 1, bias [0, -Kp, -Kd], ctrl = tau_ff + Kp q_des + Kd qd_des, clamped by forcerange.
  The plant rewrites bias when a setpoint carries other gains (e.g. Kp = 0 for the damping fallback). -->
<mujoco model="wbmpc_humanoid">
  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>
  <option timestep="0.00005" integrator="Euler" gravity="0 0 -9.81"/>
  <default>
    <default class="robot">
      <joint damping="0" frictionloss="0"/>
      <geom contype="1" conaffinity="0" rgba="0.75 0.75 0.78 1"/>
      <site rgba="1 0.3 0.1 1" group="3"/>
      <default class="visual">
        <geom contype="0" conaffinity="0" group="1" rgba="0.45 0.6 0.35 1"/>
      </default>
      <default class="collision">
        <site group="4" rgba="0.2 0.6 1 0.3"/>
      </default>
      <default class="contact">
        <geom condim="3" friction="1.0 0.005 0.0001" solref="0.004 1" rgba="0.9 0.2 0.2 1"/>
      </default>
    </default>
  </default>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" contype="1" conaffinity="1" rgba="0.8 0.8 0.8 1"/>
    <body name="base" pos="0 0 0.65" childclass="robot">
      <freejoint name="root"/>
      <inertial pos="0.009598 0.000935 0.151714" mass="7.954054" fullinertia="0.168459 0.101358 0.091754 0.000124 0.006493 0.000278"/>
      <site name="coll_torso" class="collision" pos="0.023 0 0.12" size="0.15"/>
      <geom class="visual" type="capsule" size="0.022" fromto="0 0 0 0 0.082 0"/>
      <geom class="visual" type="capsule" size="0.022" fromto="0 0 0 0.01911 0.17608 0.30392"/>
      <geom class="visual" type="capsule" size="0.022" fromto="0 0 0 0 -0.082 0"/>
      <geom class="visual" type="capsule" size="0.022" fromto="0 0 0 0.01911 -0.17608 0.30392"/>
      <geom name="torso" type="box" size="0.075 0.15 0.175" pos="0.023 0 0.08"/>
      <body name="left_hip_yaw" pos="0 0.082 0" quat="0.996194695 0 -0.08715578 0">
        <joint name="left_hip_yaw" axis="0 0 -1" range="-0.8 0.8" armature="0.01188"/>
        <inertial pos="-0.065362 -0.000128 -0.063947" mass="0.842752" fullinertia="0.001502 0.001361 0.00117 4e-06 0.000533 0"/>
        <geom class="visual" type="capsule" size="0.022" fromto="0 0 0 -0.06435 0 -0.07499"/>
        <body name="left_hip_abad" pos="-0.06435 0 -0.07499" quat="0.976296041 0 0.216439461 0">
          <joint name="left_hip_abad" axis="1 0 0" range="-0.5 0.8" armature="0.01188"/>
          <inertial pos="0.067579 -0.013035 0.000132" mass="1.199631" fullinertia="0.001745 0.003338 0.001951 3e-06 -8.2e-05 -1e-05"/>
          <geom class="visual" type="capsule" size="0.022" fromto="0 0 0 0.08837 -0.00284 -0.01385"/>
          <body name="left_upper_leg" pos="0.08837 -0.00284 -0.01385" quat="0.991444887 0 -0.130526 0">
            <joint name="left_hip_pitch" axis="0 1 0" range="-2.0 1.2" armature="0.0198"/>
            <inertial pos="-0.0011 0.026032 -0.078842" mass="2.634789" fullinertia="0.024489 0.026049 0.003812 6.8e-05 0.000512 0.002657"/>
            <site name="coll_left_thigh" class="collision" pos="-0.0065 0 -0.125" size="0.05"/>
            <geom class="visual" type="capsule" size="0.022" fromto="0 0 0 -0.01306 0 -0.24916"/>
            <body name="left_lower_leg" pos="-0.01306 0 -0.24916">
              <joint name="left_knee" axis="0 1 0" range="0.0 2.4" armature="0.0792"/>
              <inertial pos="0.005232 0.000457 -0.131581" mass="0.346291" fullinertia="0.002952 0.002943 0.000238 0 8.3e-05 3.3e-05"/>
              <site name="coll_left_shin" class="collision" pos="0 0 -0.14" size="0.04"/>
              <site name="coll_left_knee" class="collision" pos="0 0 0" size="0.045"/>
              <geom class="visual" type="capsule" size="0.022" fromto="0 0 0 0 0 -0.2785"/>
              <body name="left_foot" pos="0 0 -0.2785">
                <joint name="left_ankle" axis="0 1 0" range="-1.5 1.5" armature="0.04752"/>
                <inertial pos="0.0226590944 0 -0.0139935027" mass="0.281583" fullinertia="9.25160815e-05 0.000815682195 0.000778166113 0 -5.41663395e-05 0"/>
                <site name="coll_left_toe" class="collision" pos="0.075 0 -0.02" size="0.025"/>
                <site name="coll_left_heel" class="collision" pos="-0.04 0 -0.02" size="0.025"/>
                <geom class="visual" type="box" size="0.0875 0.02 0.01" pos="0.0175 0 -0.02"/>
                <site name="left_toe" pos="0.085 0 -0.03" size="0.005"/>
                <geom name="left_toe" class="contact" type="sphere" size="0.01" pos="0.085 0 -0.02"/>
                <site name="left_heel" pos="-0.05 0 -0.03" size="0.005"/>
                <geom name="left_heel" class="contact" type="sphere" size="0.01" pos="-0.05 0 -0.02"/>
              </body>
            </body>
          </body>
        </body>
      </body>
      <body name="left_shoulder" pos="0.01911 0.17608 0.30392">
        <joint name="left_shoulder_pitch" axis="0 1 0" range="-2.6 2.6" armature="0.01188"/>
        <inertial pos="0.009518 0.053027 6e-05" mass="0.788506" fullinertia="0.001363 0.000759 0.000866 2.4e-05 -2e-06 1e-06"/>
        <geom class="visual" type="capsule" size="0.022" fromto="0 0 0 0 0.0576 0"/>
        <body name="left_shoulder_2" pos="0 0.0576 0">
          <joint name="left_shoulder_abad" axis="1 0 0" range="-0.2 2.6" armature="0.01188"/>
          <inertial pos="0.000117 0.000122 -0.082758" mass="0.801249" fullinertia="0.001136 0.001175 0.001241 1e-06 1.6e-05 1e-06"/>
          <geom class="visual" type="capsule" size="0.022" fromto="0 0 0 0 0 -0.1025"/>
          <body name="left_upper_arm" pos="0 0 -0.1025">
            <joint name="left_shoulder_yaw" axis="0 0 -1" range="-1.6 1.6" armature="0.01188"/>
            <inertial pos="-7.3e-05 -0.016471 -0.06321" mass="0.905588" fullinertia="0.001353 0.001804 0.000796 2e-06 1e-06 -6.1e-05"/>
            <geom class="visual" type="capsule" size="0.022" fromto="0 0 0 0 0 -0.1575"/>
            <body name="left_lower_arm" pos="0 0 -0.1575">
              <joint name="left_elbow" axis="0 1 0" range="-2.6 0.1" armature="0.01188"/>
              <inertial pos="-0.00708267028 -7.27910644e-05 -0.100464619" mass="0.34939" fullinertia="0.00359374588 0.00364679619 7.80503135e-05 -5.17034931e-10 -4.58779802e-05 -1.96791392e-06"/>
              <geom class="visual" type="capsule" size="0.018" fromto="0 0 0 0 0 -0.27"/>
              <site name="left_hand" pos="0 0 -0.27" size="0.025"/>
              <site name="coll_left_elbow" class="collision" pos="0 0 0" size="0.035"/>
              <site name="coll_left_hand" class="collision" pos="0 0 -0.25" size="0.035"/>
            </body>
          </body>
        </body>
      </body>
      <body name="right_hip_yaw" pos="0 -0.082 0" quat="0.996194695 0 -0.08715578 0">
        <joint name="right_hip_yaw" axis="0 0 1" range="-0.8 0.8" armature="0.01188"/>
        <inertial pos="-0.065362 0.000128 -0.063947" mass="0.842752" fullinertia="0.001502 0.001361 0.00117 -4e-06 -0.000533 0"/>
        <geom class="visual" type="capsule" size="0.022" fromto="0 0 0 -0.06435 0 -0.07499"/>
        <body name="right_hip_abad" pos="-0.06435 0 -0.07499" quat="0.976296041 0 0.216439461 0">
          <joint name="right_hip_abad" axis="-1 0 0" range="-0.5 0.8" armature="0.01188"/>
          <inertial pos="0.067579 0.013035 0.000132" mass="1.199631" fullinertia="0.001745 0.003338 0.001951 -3e-06 8.2e-05 -1e-05"/>
          <geom class="visual" type="capsule" size="0.022" fromto="0 0 0 0.08837 0.00284 -0.01385"/>
          <body name="right_upper_leg" pos="0.08837 0.00284 -0.01385" quat="0.991444887 0 -0.130526 0">
            <joint name="right_hip_pitch" axis="0 1 0" range="-2.0 1.2" armature="0.0198"/>
            <inertial pos="-0.0011 -0.026032 -0.078842" mass="2.634789" fullinertia="0.024489 0.026049 0.003812 -6.8e-05 -0.000512 0.002657"/>
            <site name="coll_right_thigh" class="collision" pos="-0.0065 0 -0.125" size="0.05"/>
            <geom class="visual" type="capsule" size="0.022" fromto="0 0 0 -0.01306 0 -0.24916"/>
            <body name="right_lower_leg" pos="-0.01306 0 -0.24916">
              <joint name="right_knee" axis="0 1 0" range="0.0 2.4" armature="0.0792"/>
              <inertial pos="0.005232 -0.000457 -0.131581" mass="0.346291" fullinertia="0.002952 0.002943 0.000238 0 -8.3e-05 3.3e-05"/>
              <site name="coll_right_shin" class="collision" pos="0 0 -0.14" size="0.04"/>
              <site name="coll_right_knee" class="collision" pos="0 0 0" size="0.045"/>
              <geom class="visual" type="capsule" size="0.022" fromto="0 0 0 0 0 -0.2785"/>
              <body name="right_foot" pos="0 0 -0.2785">
                <joint name="right_ankle" axis="0 1 0" range="-1.5 1.5" armature="0.04752"/>
                <inertial pos="0.0226590944 0 -0.0139935027" mass="0.281583" fullinertia="9.25160815e-05 0.000815682195 0.000778166113 0 5.38336605e-05 0"/>
                <site name="coll_right_toe" class="collision" pos="0.075 0 -0.02" size="0.025"/>
                <site name="coll_right_heel" class="collision" pos="-0.04 0 -0.02" size="0.025"/>
                <geom class="visual" type="box" size="0.0875 0.02 0.01" pos="0.0175 0 -0.02"/>
                <site name="right_toe" pos="0.085 0 -0.03" size="0.005"/>
                <geom name="right_toe" class="contact" type="sphere" size="0.01" pos="0.085 0 -0.02"/>
                <site name="right_heel" pos="-0.05 0 -0.03" size="0.005"/>
                <geom name="right_heel" class="contact" type="sphere" size="0.01" pos="-0.05 0 -0.02"/>
              </body>
            </body>
          </body>
        </body>
      </body>
      <body name="right_shoulder" pos="0.01911 -0.17608 0.30392">
        <joint name="right_shoulder_pitch" axis="0 1 0" range="-2.6 2.6" armature="0.01188"/>
        <inertial pos="0.009518 -0.053027 6e-05" mass="0.788506" fullinertia="0.001363 0.000759 0.000866 -2.4e-05 2e-06 1e-06"/>
        <geom class="visual" type="capsule" size="0.022" fromto="0 0 0 0 -0.0576 0"/>
        <body name="right_shoulder_2" pos="0 -0.0576 0">
          <joint name="right_shoulder_abad" axis="-1 0 0" range="-0.2 2.6" armature="0.01188"/>
          <inertial pos="0.000117 -0.000122 -0.082758" mass="0.801249" fullinertia="0.001136 0.001175 0.001241 -1e-06 -1.6e-05 1e-06"/>
          <geom class="visual" type="capsule" size="0.022" fromto="0 0 0 0 0 -0.1025"/>
          <body name="right_upper_arm" pos="0 0 -0.1025">
            <joint name="right_shoulder_yaw" axis="0 0 1" range="-1.6 1.6" armature="0.01188"/>
            <inertial pos="-7.3e-05 0.016471 -0.06321" mass="0.905588" fullinertia="0.001353 0.001804 0.000796 -2e-06 -1e-06 -6.1e-05"/>
            <geom class="visual" type="capsule" size="0.022" fromto="0 0 0 0 0 -0.1575"/>
            <body name="right_lower_arm" pos="0 0 -0.1575">
              <joint name="right_elbow" axis="0 1 0" range="-2.6 0.1" armature="0.01188"/>
              <inertial pos="-0.00708267028 -7.27910644e-05 -0.100464619" mass="0.34939" fullinertia="0.00359374588 0.00364679619 7.80503135e-05 -5.17034931e-10 -4.58779802e-05 -1.96791392e-06"/>
              <geom class="visual" type="capsule" size="0.018" fromto="0 0 0 0 0 -0.27"/>
              <site name="right_hand" pos="0 0 -0.27" size="0.025"/>
              <site name="coll_right_elbow" class="collision" pos="0 0 0" size="0.035"/>
              <site name="coll_right_hand" class="collision" pos="0 0 -0.25" size="0.035"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <general name="left_hip_yaw" joint="left_hip_yaw" gaintype="fixed" biastype="affine" gainprm="1" biasprm="0 -50.0 -2.0" forcerange="-34.0 34.0"/>
    <general name="left_hip_abad" joint="left_hip_abad" gaintype="fixed" biastype="affine" gainprm="1" biasprm="0 -50.0 -2.0" forcerange="-34.0 34.0"/>
    <general name="left_hip_pitch" joint="left_hip_pitch" gaintype="fixed" biastype="affine" gainprm="1" biasprm="0 -50.0 -2.0" forcerange="-72.0 72.0"/>
    <general name="left_knee" joint="left_knee" gaintype="fixed" biastype="affine" gainprm="1" biasprm="0 -50.0 -2.0" forcerange="-144.0 144.0"/>
    <general name="left_ankle" joint="left_ankle" gaintype="fixed" biastype="affine" gainprm="1" biasprm="0 -50.0 -2.0" forcerange="-68.0 68.0"/>
    <general name="left_shoulder_pitch" joint="left_shoulder_pitch" gaintype="fixed" biastype="affine" gainprm="1" biasprm="0 -50.0 -2.0" forcerange="-34.0 34.0"/>
    <general name="left_shoulder_abad" joint="left_shoulder_abad" gaintype="fixed" biastype="affine" gainprm="1" biasprm="0 -50.0 -2.0" forcerange="-34.0 34.0"/>
    <general name="left_shoulder_yaw" joint="left_shoulder_yaw" gaintype="fixed" biastype="affine" gainprm="1" biasprm="0 -50.0 -2.0" forcerange="-34.0 34.0"/>
    <general name="left_elbow" joint="left_elbow" gaintype="fixed" biastype="affine" gainprm="1" biasprm="0 -50.0 -2.0" forcerange="-55.0 55.0"/>
    <general name="right_hip_yaw" joint="right_hip_yaw" gaintype="fixed" biastype="affine" gainprm="1" biasprm="0 -50.0 -2.0" forcerange="-34.0 34.0"/>
    <general name="right_hip_abad" joint="right_hip_abad" gaintype="fixed" biastype="affine" gainprm="1" biasprm="0 -50.0 -2.0" forcerange="-34.0 34.0"/>
    <general name="right_hip_pitch" joint="right_hip_pitch" gaintype="fixed" biastype="affine" gainprm="1" biasprm="0 -50.0 -2.0" forcerange="-72.0 72.0"/>
    <general name="right_knee" joint="right_knee" gaintype="fixed" biastype="affine" gainprm="1" biasprm="0 -50.0 -2.0" forcerange="-144.0 144.0"/>
    <general name="right_ankle" joint="right_ankle" gaintype="fixed" biastype="affine" gainprm="1" biasprm="0 -50.0 -2.0" forcerange="-68.0 68.0"/>
    <general name="right_shoulder_pitch" joint="right_shoulder_pitch" gaintype="fixed" biastype="affine" gainprm="1" biasprm="0 -50.0 -2.0" forcerange="-34.0 34.0"/>
    <general name="right_shoulder_abad" joint="right_shoulder_abad" gaintype="fixed" biastype="affine" gainprm="1" biasprm="0 -50.0 -2.0" forcerange="-34.0 34.0"/>
    <general name="right_shoulder_yaw" joint="right_shoulder_yaw" gaintype="fixed" biastype="affine" gainprm="1" biasprm="0 -50.0 -2.0" forcerange="-34.0 34.0"/>
    <general name="right_elbow" joint="right_elbow" gaintype="fixed" biastype="affine" gainprm="1" biasprm="0 -50.0 -2.0" forcerange="-55.0 55.0"/>
  </actuator>
</mujoco>
