<!--
  Nigel: the 1:14-scale AutoDRIVE Ackermann car, as a MuJoCo model.

  Frames, signs, actuators and sensors are documented in models/README.md, and so are the reasons
  behind every calibrated number ("Calibration"); the vehicle figures are in docs/design.md §2.

  The file holds the car only (no floor), so it can be included in any scene: models/scene.xml adds
  the floor and lights. Variants (friction, mass, timestep, tire shape, motor constants) are built in
  code by testbed.car.variant.build_spec, never by editing copies of this file.

  Body frame: origin at the rear-axle centre, x forward, y left, z up; at rest the origin sits one
  wheel radius (0.0325 m) above the floor.
-->
<mujoco model="nigel">
  <compiler angle="radian" autolimits="true"/>

  <!-- 30 Hz control, 10 physics substeps: timestep = (1/30)/10 s (docs/physics-cost.md chose it). -->
  <option timestep="0.0033333333333333335" integrator="implicitfast" cone="elliptic" impratio="10"
          solver="Newton" iterations="50" tolerance="1e-10"/>

  <default>
    <default class="nigel">
      <geom contype="0" conaffinity="0" group="2" rgba="0.15 0.45 0.85 1"/>
      <default class="tire">
        <!-- Sliding friction mu = 0.4 (docs/design.md §2, polished concrete); torsional friction 0.002 m, the
             pivot (scrub) resistance of a 25 x 10 mm contact patch; the floor carries the same values.
             Reasons for these and the softness: models/README.md, "Calibration". -->
        <geom type="ellipsoid" size="0.0325 0.0125 0.0325" contype="1" conaffinity="1" condim="4"
              friction="0.4 0.002 0" solref="0.01 1" solimp="0.95 0.99 0.001" group="0"
              rgba="0.1 0.1 0.1 1"/>
      </default>
      <default class="wheel_spin">
        <joint type="hinge" axis="0 1 0" damping="2e-5" armature="1e-6"/>
      </default>
      <default class="knuckle">
        <joint type="hinge" axis="0 0 1" damping="1e-4" armature="1e-6"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="chassis" childclass="nigel" pos="0 0 0.0325">
      <freejoint name="chassis_free"/>
      <!-- 2.499 kg of the car's 2.68 kg; with wheels, knuckles and steering link the whole car has
           its CG 0.0623 m behind the front axle, 0.055 m above the floor, and yaw inertia
           0.0194 kg m^2 about the CG (checked by tests/car/test_model.py). -->
      <inertial pos="0.079218 0 0.02413" mass="2.499" diaginertia="0.0054 0.0146 0.017398"/>
      <geom name="chassis_plate" type="box" pos="0.07075 0 0.0125" size="0.159 0.0875 0.004"
            rgba="0.2 0.2 0.22 1"/>
      <geom name="chassis_body" type="box" pos="0.07075 0 0.07" size="0.12 0.06 0.05"
            rgba="0.15 0.45 0.85 0.8"/>
      <geom name="sensor_tower" type="cylinder" pos="0.05 0 0.17" size="0.03 0.05"
            rgba="0.3 0.3 0.3 1"/>
      <site name="rear_axle" pos="0 0 0" size="0.01" rgba="1 0.2 0.2 1"/>
      <site name="cg_marker" pos="0.0792 0 0.0225" size="0.006" rgba="1 1 0 1"/>

      <!-- Rear axle: two driven wheels joined by an open differential (tendon rear_differential). -->
      <body name="rear_left_wheel" pos="0 0.0765 0">
        <inertial pos="0 0 0" mass="0.04" diaginertia="1.264e-5 2.1125e-5 1.264e-5"/>
        <joint name="rear_left_spin" class="wheel_spin"/>
        <geom name="rear_left_tire" class="tire"/>
      </body>
      <body name="rear_right_wheel" pos="0 -0.0765 0">
        <inertial pos="0 0 0" mass="0.04" diaginertia="1.264e-5 2.1125e-5 1.264e-5"/>
        <joint name="rear_right_spin" class="wheel_spin"/>
        <geom name="rear_right_tire" class="tire"/>
      </body>

      <!-- Front axle. The steering link is the virtual bicycle-equivalent wheel at the front-axle
           centre: its hinge angle is delta. The knuckles follow it through the equality constraints
           below; the link itself touches nothing. -->
      <body name="steering_link" pos="0.1415 0 0">
        <inertial pos="0 0 0" mass="0.001" diaginertia="1e-7 1e-7 1e-7"/>
        <joint name="steer" type="hinge" axis="0 0 1" armature="5e-4" damping="0"/>
        <geom name="steering_marker" type="box" size="0.02 0.002 0.002" rgba="1 0.5 0 1"/>
      </body>
      <body name="front_left_knuckle" pos="0.1415 0.0765 0">
        <inertial pos="0 0 0" mass="0.01" diaginertia="2e-6 2e-6 2e-6"/>
        <joint name="knuckle_left" class="knuckle"/>
        <body name="front_left_wheel">
          <inertial pos="0 0 0" mass="0.04" diaginertia="1.264e-5 2.1125e-5 1.264e-5"/>
          <joint name="front_left_spin" class="wheel_spin"/>
          <geom name="front_left_tire" class="tire"/>
        </body>
      </body>
      <body name="front_right_knuckle" pos="0.1415 -0.0765 0">
        <inertial pos="0 0 0" mass="0.01" diaginertia="2e-6 2e-6 2e-6"/>
        <joint name="knuckle_right" class="knuckle"/>
        <body name="front_right_wheel">
          <inertial pos="0 0 0" mass="0.04" diaginertia="1.264e-5 2.1125e-5 1.264e-5"/>
          <joint name="front_right_spin" class="wheel_spin"/>
          <geom name="front_right_tire" class="tire"/>
        </body>
      </body>
    </body>
  </worldbody>

  <tendon>
    <!-- Open differential: the tendon's velocity is the mean rear-wheel speed, and its force is
         split equally between the two wheels (0.5 each). -->
    <fixed name="rear_differential">
      <joint joint="rear_left_spin" coef="0.5"/>
      <joint joint="rear_right_spin" coef="0.5"/>
    </fixed>
  </tendon>

  <equality>
    <!-- Ackermann linkage: knuckle = c1 d + c2 d^2 + c3 d^3 + c4 d^4 of the bicycle angle d, the
         minimax quartic fit of delta_L = atan(2L tan d / (2L - W tan d)) over |d| <= 0.5236
         (max fit error 7.0e-4 rad). The right knuckle is the mirror image: delta_R(d) = -delta_L(-d). -->
    <joint name="ackermann_left" joint1="knuckle_left" joint2="steer"
           polycoef="0 1.0048844 0.55059416 0.21550555 -0.12066548" solref="0.004 1"
           solimp="0.999 0.9999 0.001"/>
    <joint name="ackermann_right" joint1="knuckle_right" joint2="steer"
           polycoef="0 1.0048844 -0.55059416 0.21550555 0.12066548" solref="0.004 1"
           solimp="0.999 0.9999 0.001"/>
  </equality>

  <actuator>
    <!-- DC motor through a PWM speed controller, driving the differential. With throttle tau in
         [-1, 1] (ctrl) and mean rear-wheel speed w (rad/s), the tendon torque is
           tau * (g - b_m w) - b_0 w
         (gainprm = g 0 -b_m; biasprm = 0 0 -b_0): g is the stall torque, b_m the back-EMF damping
         that acts while the PWM switch is on, b_0 the drivetrain drag that acts always. -->
    <general name="drive_motor" tendon="rear_differential" ctrlrange="-1 1"
             gaintype="affine" gainprm="0.2406 0 -0.002213" biastype="affine"
             biasprm="0 0 -0.02694"/>
    <!-- Steering servo. ctrl is the commanded steering rate (rad/s), limited to the servo's slew
         rate 5.51 rad/s; the actuator state (act) integrates it into the servo's target angle,
         limited to the steering range 0.5236 rad; a PD servo (kp 20, critically damped with the
         link's armature) holds the steering link on that target. testbed.car.rig.CarRig turns a steering
         command delta_cmd into ctrl once per control step. -->
    <general name="steering_servo" joint="steer" ctrlrange="-5.51 5.51" dyntype="integrator"
             actlimited="true" actrange="-0.5236 0.5236" gaintype="fixed" gainprm="20"
             biastype="affine" biasprm="0 -20 -0.2"/>
  </actuator>

  <sensor>
    <framepos name="rear_axle_pos" objtype="site" objname="rear_axle"/>
    <framequat name="rear_axle_quat" objtype="site" objname="rear_axle"/>
    <velocimeter name="rear_axle_vel" site="rear_axle"/>
    <gyro name="rear_axle_gyro" site="rear_axle"/>
    <jointpos name="steer_angle" joint="steer"/>
    <jointpos name="knuckle_left_angle" joint="knuckle_left"/>
    <jointpos name="knuckle_right_angle" joint="knuckle_right"/>
    <tendonvel name="rear_wheel_speed" tendon="rear_differential"/>
    <actuatorfrc name="drive_torque" actuator="drive_motor"/>
  </sensor>
</mujoco>
