<!-- armlab elbow: the plant of DESIGN.md section 1.
     Fixed upper arm, forearm on a hinge (0 = hanging, flexion positive), two muscles on
     spatial tendons over a 2 cm pulley that turns with the forearm, so both moment arms are
     0.020 m at every angle. Origin heights give musculotendon lengths of 0.1280 m (flexor) and
     0.3071 m (extensor) at 75 deg. Mass and inertia of forearm+hand from OpenSim Arm26.
     armlab finds parts by name: tendons "flexor"/"extensor", a motor on each (gear -1, so a
     positive ctrl is a pull), one hinge, and an optional body "payload" whose mass is set at
     run time. -->
<mujoco model="armlab_elbow">
  <compiler angle="degree"/>
  <!-- no geom collides (contype 0), so skip collision detection altogether -->
  <option timestep="0.001" gravity="0 0 -9.80665">
    <flag contact="disable"/>
  </option>
  <visual>
    <global offwidth="1280" offheight="720"/>
  </visual>
  <default>
    <geom contype="0" conaffinity="0"/>
    <site size="0.004" rgba="0.9 0.9 0.9 1"/>
  </default>
  <worldbody>
    <light name="key" pos="0.5 -1 1.2" dir="-0.4 0.8 -0.8"/>
    <camera name="overview" pos="0.25 -0.9 0.1" xyaxes="1 0.25 0 0 0 1"/>
    <body name="upper_arm" pos="0 0 0">
      <geom name="shoulder" type="sphere" pos="0 0 0.31" size="0.045" rgba="0.75 0.72 0.68 1"/>
      <geom name="upper_arm" type="capsule" fromto="0 0 0.03 0 0 0.29" size="0.032" rgba="0.82 0.78 0.72 1"/>
      <geom name="elbow_bracket" type="box" pos="0 0 0.035" size="0.03 0.03 0.012" rgba="0.45 0.47 0.5 1"/>
      <site name="flexor_origin" pos="0.02 0 0.08833"/>
      <site name="extensor_origin" pos="-0.02 0 0.26394"/>
      <!-- side sites just below the pulley choose the lower wrap side for both tendons -->
      <site name="flexor_side" pos="0.03 0 -0.03" size="0.001" rgba="0 0 0 0"/>
      <site name="extensor_side" pos="-0.03 0 -0.03" size="0.001" rgba="0 0 0 0"/>
      <body name="forearm" pos="0 0 0">
        <joint name="elbow" type="hinge" axis="0 -1 0" range="0 130" frictionloss="0.1" damping="0"/>
        <inertial pos="0 0 -0.181479" mass="1.534315" diaginertia="0.020062 0.020062 0.0012"/>
        <geom name="pulley" type="cylinder" size="0.02 0.012" euler="90 0 0" rgba="0.55 0.57 0.6 1"/>
        <geom name="forearm" type="capsule" fromto="0 0 -0.03 0 0 -0.25" size="0.026" rgba="0.82 0.78 0.72 1"/>
        <geom name="wrist" type="sphere" pos="0 0 -0.26" size="0.024" rgba="0.75 0.72 0.68 1"/>
        <geom name="hand" type="ellipsoid" pos="0 0 -0.31" size="0.018 0.042 0.05" rgba="0.86 0.8 0.74 1"/>
        <!-- cable anchors on the drum, 1 cm along the tangent where each cable leaves it -->
        <site name="flexor_insertion" pos="-0.022214 0 0.002557"/>
        <site name="extensor_insertion" pos="-0.015374 0 -0.016237"/>
        <body name="payload" pos="0 0 -0.33">
          <inertial pos="0 0 0" mass="1e-6" diaginertia="1e-9 1e-9 1e-9"/>
          <geom name="payload" type="sphere" size="0.035" rgba="0.25 0.45 0.85 1"/>
        </body>
      </body>
    </body>
  </worldbody>
  <tendon>
    <spatial name="flexor" width="0.003" rgba="0.8 0.3 0.3 1">
      <site site="flexor_origin"/>
      <geom geom="pulley" sidesite="flexor_side"/>
      <site site="flexor_insertion"/>
    </spatial>
    <spatial name="extensor" width="0.003" rgba="0.3 0.3 0.8 1">
      <site site="extensor_origin"/>
      <geom geom="pulley" sidesite="extensor_side"/>
      <site site="extensor_insertion"/>
    </spatial>
  </tendon>
  <actuator>
    <motor name="flexor" tendon="flexor" gear="-1" ctrllimited="true" ctrlrange="0 100000"/>
    <motor name="extensor" tendon="extensor" gear="-1" ctrllimited="true" ctrlrange="0 100000"/>
  </actuator>
</mujoco>
