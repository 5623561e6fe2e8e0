<!--
  arm7: the bundled 7-DoF torque-controlled arm of momobs-jax (written for this project).

  Kinematics: the 7-DoF layout of the Franka Emika Panda (modified Denavit-Hartenberg,
  a = 0, 0, 0, 0.0825, -0.0825, 0, 0.088 m; d = 0.333, 0, 0.316, 0, 0.384, 0, 0 m; flange 0.107 m).

  Inertial parameters (mass, centre of mass and inertia about it, in each link's frame):
  the dynamic identification of a real Panda by
    C. Gaz, M. Cognetti, A. Oliva, P. Robuffo Giordano, A. De Luca,
    "Dynamic Identification of the Franka Emika Panda Robot With Retrieval of Feasible
    Parameters Using Penalty-Based Optimization", IEEE Robotics and Automation Letters 4(4),
    pp. 4147-4154, 2019 (values as distributed with that work; link 7 without the hand).

  Added for this project (not part of the identification): rotor inertia (armature) and a
  small viscous joint damping, both modelled (they enter M and qfrc_passive, so the
  observer knows them); capsule collision geometry sized to the links, colliding with the
  scene (contype 1, conaffinity 0: no self-collision); the end-effector site "ee" at the
  flange; plain explicit Euler at 1 kHz with implicit damping off (eulerdamp), so that the
  discrete momentum balance closes exactly (SPEC section 1).
-->
<mujoco model="arm7">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="Euler" gravity="0 0 -9.81">
    <flag eulerdamp="disable"/>
  </option>

  <default>
    <joint type="hinge" axis="0 0 1" damping="0.1"/>
    <geom type="capsule" contype="1" conaffinity="0" condim="3" friction="0.6 0.005 0.0001"
          solref="0.005 1" rgba="0.85 0.85 0.88 1"/>
    <motor ctrllimited="false" gear="1"/>
  </default>

  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <body name="link0">
      <geom name="base" type="cylinder" size="0.09 0.05" pos="0 0 0.05" contype="0"/>
      <body name="link1" pos="0 0 0.333">
        <inertial pos="3.875e-03 2.081e-03 -4.762e-02" mass="4.970684"
                  fullinertia="7.0337e-01 7.0661e-01 9.1170e-03 -1.3900e-04 6.7720e-03 1.9169e-02"/>
        <joint name="joint1" range="-2.8973 2.8973" armature="0.3"/>
        <geom name="link1" size="0.06" fromto="0 0 -0.19 0 0 -0.02"/>
        <body name="link2" quat="0.70710678 -0.70710678 0 0">
          <inertial pos="-3.141e-03 -2.872e-02 3.495e-03" mass="0.646926"
                    fullinertia="7.9620e-03 2.8110e-02 2.5995e-02 -3.9250e-03 1.0254e-02 7.0400e-04"/>
          <joint name="joint2" range="-1.7628 1.7628" armature="0.3"/>
          <geom name="link2" size="0.06" fromto="0 0 -0.06 0 -0.20 0"/>
          <body name="link3" pos="0 -0.316 0" quat="0.70710678 0.70710678 0 0">
            <inertial pos="2.7518e-02 3.9252e-02 -6.6502e-02" mass="3.228604"
                      fullinertia="3.7242e-02 3.6155e-02 1.0830e-02 -4.7610e-03 -1.1396e-02 -1.2805e-02"/>
            <joint name="joint3" range="-2.8973 2.8973" armature="0.3"/>
            <geom name="link3" size="0.06" fromto="0 0 -0.12 0.08 0 0"/>
            <body name="link4" pos="0.0825 0 0" quat="0.70710678 0.70710678 0 0">
              <inertial pos="-5.317e-02 1.04419e-01 2.7454e-02" mass="3.587895"
                        fullinertia="2.5853e-02 1.9552e-02 2.8323e-02 7.7960e-03 -1.3320e-03 8.6410e-03"/>
              <joint name="joint4" range="-3.0718 -0.0698" armature="0.3"/>
              <geom name="link4" size="0.06" fromto="0 0 0 -0.08 0.12 0"/>
              <body name="link5" pos="-0.0825 0.384 0" quat="0.70710678 -0.70710678 0 0">
                <inertial pos="-1.1953e-02 4.1065e-02 -3.8437e-02" mass="1.225946"
                          fullinertia="3.5549e-02 2.9474e-02 8.6270e-03 -2.1170e-03 -4.0370e-03 2.2900e-04"/>
                <joint name="joint5" range="-2.8973 2.8973" armature="0.1"/>
                <geom name="link5" size="0.05" fromto="0 0 -0.26 0 0 -0.05"/>
                <body name="link6" quat="0.70710678 0.70710678 0 0">
                  <inertial pos="6.0149e-02 -1.4117e-02 -1.0517e-02" mass="1.666555"
                            fullinertia="1.9640e-03 4.3540e-03 5.4330e-03 1.0900e-04 -1.1580e-03 3.4100e-04"/>
                  <joint name="joint6" range="-0.0175 3.7525" armature="0.1"/>
                  <geom name="link6" size="0.05" fromto="0 0 -0.03 0.088 0 0"/>
                  <body name="link7" pos="0.088 0 0" quat="0.70710678 0.70710678 0 0">
                    <inertial pos="1.0517e-02 -4.252e-03 6.1597e-02" mass="7.35522e-01"
                              fullinertia="1.2516e-02 1.0027e-02 4.8150e-03 -4.2800e-04 -1.1960e-03 -7.4100e-04"/>
                    <joint name="joint7" range="-2.8973 2.8973" armature="0.1"/>
                    <geom name="link7" size="0.045" fromto="0 0 0 0 0 0.09"/>
                    <site name="ee" pos="0 0 0.107" size="0.01"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="motor1" joint="joint1"/>
    <motor name="motor2" joint="joint2"/>
    <motor name="motor3" joint="joint3"/>
    <motor name="motor4" joint="joint4"/>
    <motor name="motor5" joint="joint5"/>
    <motor name="motor6" joint="joint6"/>
    <motor name="motor7" joint="joint7"/>
  </actuator>

  <keyframe>
    <key name="home" qpos="0 -0.785 0 -2.356 0 1.571 0.785"/>
  </keyframe>
</mujoco>
