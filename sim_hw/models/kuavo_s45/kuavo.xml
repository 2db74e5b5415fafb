<mujoco model="kuavo4pro_s45">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="implicitfast" cone="pyramidal"/>
  <size memory="20M"/>
  <visual><global offwidth="1280" offheight="720"/><quality shadowsize="4096"/></visual>
  <asset>


  </asset>
  <default>
    <default class="kuavo">
      <geom contype="2" conaffinity="1" condim="3" group="1" density="0" rgba="0.75 0.77 0.8 1"/>
      <site group="4" size="0.01"/>
      <default class="leg1"><joint axis="1 0 0" armature="0.05" damping="0.2" frictionloss="1"/></default>
      <default class="leg2"><joint axis="0 0 1" armature="0.025" damping="0.2" frictionloss="0.5"/></default>
      <default class="leg3"><joint axis="0 1 0" armature="0.025" damping="0.2" frictionloss="0.5"/></default>
      <default class="leg4"><joint axis="0 1 0" armature="0.05" damping="0.2" frictionloss="1"/></default>
      <default class="leg5"><joint axis="0 1 0" armature="0.05" damping="0.2" frictionloss="0.2"/></default>
      <default class="leg6"><joint axis="1 0 0" armature="0.05" damping="0.2" frictionloss="0.2"/></default>
      <default class="arm1"><joint axis="0 1 0" armature="0.025" damping="0.2" frictionloss="0.5"/></default>
      <default class="arm2"><joint axis="1 0 0" armature="0.02" damping="0.2" frictionloss="0.3"/></default>
      <default class="arm3"><joint axis="0 0 1" armature="0.02" damping="0.2" frictionloss="0.2"/></default>
      <default class="arm4"><joint axis="0 1 0" armature="0.02" damping="0.2" frictionloss="0.3"/></default>
      <default class="arm5"><joint axis="0 0 1" armature="0.01" damping="0.2" frictionloss="0.1"/></default>
      <default class="arm6"><joint axis="1 0 0" armature="0.01" damping="0.2" frictionloss="0.1"/></default>
      <default class="arm7"><joint axis="0 1 0" armature="0.01" damping="0.2" frictionloss="0.1"/></default>
      <default class="head1"><joint axis="0 0 1" armature="0.005" damping="0.2" frictionloss="0.05"/></default>
      <default class="head2"><joint axis="0 1 0" armature="0.005" damping="0.2" frictionloss="0.05"/></default>
      <default class="foot"><geom type="box" condim="3" friction="1.0 0.02 0.01" rgba="0.2 0.2 0.22 1"/></default>
      <default class="decor"><geom contype="0" conaffinity="0" group="2"/></default>
    </default>
    <default class="terrain"><geom type="box" contype="1" conaffinity="2" group="0" rgba="0.55 0.6 0.66 1"/></default>
    <default class="obstacle"><geom contype="1" conaffinity="2" group="0" rgba="0.8 0.45 0.3 1"/></default>
  </default>
  <worldbody>


    <body name="base_link" childclass="kuavo" pos="0 0 0.861534" quat="0.999688 -0 0.0249974 0">
      <freejoint name="floating_base"/>
      <inertial pos="-0.0185005 0.00031952 0.1929569" mass="22.112938" fullinertia="0.93103133 0.82590532 0.27686612 0.00011763 -0.07210993 6.88e-06"/>
      <site name="imu" pos="0 0 0"/>
      <camera name="track" mode="trackcom" pos="1.6 -2.6 0.5" xyaxes="0.85 0.53 0 -0.12 0.2 0.97"/>
      <geom name="base_col0" type="box" size="0.1 0.12 0.15" pos="0 0 0.15"/>
      <geom name="base_col1" type="box" size="0.11 0.17 0.12" pos="-0.02 0 0.42"/>
      <site name="lidar" pos="0.13 0 0.35" xyaxes="0.970645 0 -0.240519 2.9455e-17 -1 1.1887e-16"/>
      <body name="lidar_link" pos="0.13 0 0.35"><inertial pos="0 0 0" mass="0.269" diaginertia="1e-4 1e-4 1e-4"/><geom name="lidar_shell" class="decor" type="cylinder" size="0.033 0.03" rgba="0.1 0.1 0.1 1"/></body>
      <body name="leg_l1_link" pos="-0.0025 0.087 -0.066">
        <inertial pos="-0.00430148 -2.708e-05 -0.00851195" mass="1.71093115" fullinertia="0.00206092 0.00277274 0.00370826 1.97e-06 6.944e-05 -5.1e-06"/>
        <joint name="leg_l1_joint" class="leg1" range="-0.3142 0.6632"/>
        <body name="leg_l2_link" pos="0 0 0">
          <inertial pos="0 -0.00231118 -0.09062539" mass="0.58029165" fullinertia="0.00223984 0.00123175 0.00146391 0 3e-08 -6.98e-06"/>
          <joint name="leg_l2_joint" class="leg2" range="-0.8727 0.7854"/>
          <body name="leg_l3_link" pos="0.0005004 -0.001 -0.1287">
            <inertial pos="0.00150537 0.01199614 -0.08411619" mass="4.50393141" fullinertia="0.0389365 0.03942609 0.00999961 7.866e-05 0.00102086 0.00219138"/>
            <joint name="leg_l3_joint" class="leg3" range="-2.0071 1.5708"/>
            <geom name="leg_l3_col0" type="capsule" size="0.06" fromto="0 0 -0.03 0 0 -0.25"/>
            <body name="leg_l4_link" pos="-6.87e-05 0 -0.284">
              <inertial pos="0.00696242 5.314e-05 -0.11549851" mass="1.62776815" fullinertia="0.01243912 0.01229563 0.00097937 -2.29e-06 5.881e-05 -2.895e-05"/>
              <joint name="leg_l4_joint" class="leg4" range="0 2.5307"/>
              <geom name="leg_l4_col0" type="capsule" size="0.04" fromto="0 0 -0.03 0 0 -0.30"/>
              <body name="leg_l5_link" pos="-0.0004316 0 -0.346">
                <inertial pos="0 0 0" mass="0.07193524" fullinertia="6.92e-06 6.92e-06 1.218e-05 0 0 0"/>
                <joint name="leg_l5_joint" class="leg5" range="-0.8727 0.3491"/>
                <body name="leg_l6_link" pos="0 0 0">
                  <inertial pos="0.03732754 -2.22e-06 -0.03883977" mass="0.49861272" fullinertia="0.00039242 0.00158655 0.00172576 3e-08 4.664e-05 0"/>
                  <joint name="leg_l6_joint" class="leg6" range="-0.2618 0.2618"/>
                  <geom name="l_foot" class="foot" size="0.122002 0.04773 0.01" pos="0.048838 0 -0.0495"/>
                  <site name="l_foot_toe" pos="0.17084 0 -0.0595"/>
                  <site name="l_foot_heel" pos="-0.073164 0 -0.0595"/>
                  <site name="l_foot" pos="0.048838 0 -0.0595"/>
                  <site name="l_foot_touch" type="box" size="0.132002 0.05773 0.02" pos="0.048838 0 -0.0595"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
      <body name="leg_r1_link" pos="-0.0025 -0.087 -0.066">
        <inertial pos="-0.00430148 2.708e-05 -0.00851195" mass="1.71093115" fullinertia="0.00206092 0.00277274 0.00370826 -1.97e-06 6.944e-05 5.1e-06"/>
        <joint name="leg_r1_joint" class="leg1" range="-0.6632 0.3142"/>
        <body name="leg_r2_link" pos="0 -0 0">
          <inertial pos="0 0.00231118 -0.09062539" mass="0.58029165" fullinertia="0.00223984 0.00123175 0.00146391 -0 3e-08 6.98e-06"/>
          <joint name="leg_r2_joint" class="leg2" range="-0.7854 0.8727"/>
          <body name="leg_r3_link" pos="-4.88e-05 0 -0.1287">
            <inertial pos="0.00208315 -0.01199644 -0.08411379" mass="4.50385993" fullinertia="0.03893478 0.03942522 0.01000016 -7.792e-05 0.00103064 -0.00219154"/>
            <joint name="leg_r3_joint" class="leg3" range="-2.0071 1.5708"/>
            <geom name="leg_r3_col0" type="capsule" size="0.06" fromto="0 0 -0.03 0 0 -0.25"/>
            <body name="leg_r4_link" pos="0.0001471 0 -0.284">
              <inertial pos="0.00743231 -5.343e-05 -0.11558701" mass="1.62655699" fullinertia="0.01241258 0.0122692 0.00097927 2.28e-06 6.289e-05 2.902e-05"/>
              <joint name="leg_r4_joint" class="leg4" range="0 2.5307"/>
              <geom name="leg_r4_col0" type="capsule" size="0.04" fromto="0 0 -0.03 0 0 -0.30"/>
              <body name="leg_r5_link" pos="0.0001198 0 -0.346">
                <inertial pos="0 -0 0" mass="0.07193524" fullinertia="6.92e-06 6.92e-06 1.218e-05 -0 0 -0"/>
                <joint name="leg_r5_joint" class="leg5" range="-0.8727 0.3491"/>
                <body name="leg_r6_link" pos="0 -0 0">
                  <inertial pos="0.03734098 -2.22e-06 -0.03882684" mass="0.49861272" fullinertia="0.00039238 0.00158655 0.00172579 3e-08 4.618e-05 0"/>
                  <joint name="leg_r6_joint" class="leg6" range="-0.2618 0.2618"/>
                  <geom name="r_foot" class="foot" size="0.122002 0.04773 0.01" pos="0.048838 0 -0.0495"/>
                  <site name="r_foot_toe" pos="0.17084 0 -0.0595"/>
                  <site name="r_foot_heel" pos="-0.073164 0 -0.0595"/>
                  <site name="r_foot" pos="0.048838 0 -0.0595"/>
                  <site name="r_foot_touch" type="box" size="0.132002 0.05773 0.02" pos="0.048838 0 -0.0595"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
      <body name="zarm_l1_link" pos="-0.0175 0.2927 0.4245">
        <inertial pos="-0.00083 -0.02218 0.00035" mass="0.962" fullinertia="0.00225 0.00099 0.00227 -3e-05 0 -2e-05"/>
        <joint name="zarm_l1_joint" class="arm1" range="-3.1416 1.5708"/>
        <body name="zarm_l2_link" pos="0 0 0">
          <inertial pos="-0.00791 0 -0.04655" mass="0.57" fullinertia="0.00163 0.00211 0.00122 0 5e-05 0"/>
          <joint name="zarm_l2_joint" class="arm2" range="-0.3491 2.0944"/>
          <body name="zarm_l3_link" pos="0 0 0">
            <inertial pos="0.00628 0.00107 -0.20878" mass="1.65" fullinertia="0.00815 0.00828 0.00206 -4e-05 0.00085 0.00014"/>
            <joint name="zarm_l3_joint" class="arm3" range="-1.5708 1.5708"/>
            <geom name="zarm_l3_col0" type="capsule" size="0.04" fromto="0 0 -0.03 0.01 0 -0.26"/>
            <body name="zarm_l4_link" pos="0.02 0 -0.2837">
              <inertial pos="-0.01611 0.00143 -0.04857" mass="0.429" fullinertia="0.00135 0.00114 0.00083 0 -0.0001 0"/>
              <joint name="zarm_l4_joint" class="arm4" range="-2.618 0"/>
              <body name="zarm_l5_link" pos="-0.02 0 -0.12704">
                <inertial pos="-0.00207 0.00018 -0.05079" mass="0.61" fullinertia="0.00107 0.00146 0.00083 0 -4e-05 0"/>
                <joint name="zarm_l5_joint" class="arm5" range="-1.5708 1.5708"/>
                <geom name="zarm_l5_col0" type="capsule" size="0.035" fromto="0 0 0 0 0 -0.09"/>
                <body name="zarm_l6_link" pos="0.0002 0 -0.10646">
                  <inertial pos="-0.00111 0.00335 -0.01335" mass="0.331" fullinertia="0.00022 0.00027 0.00028 0 0 0"/>
                  <joint name="zarm_l6_joint" class="arm6" range="-1.309 0.6981"/>
                  <body name="zarm_l7_link" pos="0 0 -0.021">
                    <inertial pos="0.00186 0.01014 -0.09044" mass="0.64" fullinertia="0.00071 0.0007 0.00012 1e-05 2e-05 -4e-05"/>
                    <joint name="zarm_l7_joint" class="arm7" range="-0.6981 0.6981"/>
                    <geom name="zarm_l7_col0" type="box" size="0.03 0.04 0.07" pos="0 0 -0.08"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
      <body name="zarm_r1_link" pos="-0.0175 -0.2927 0.4245">
        <inertial pos="-0.00083 0.02218 0.00035" mass="0.962" fullinertia="0.00225 0.00099 0.00227 3e-05 0 2e-05"/>
        <joint name="zarm_r1_joint" class="arm1" range="-3.1416 1.5708"/>
        <body name="zarm_r2_link" pos="0 -0 0">
          <inertial pos="-0.00791 -0 -0.04655" mass="0.57" fullinertia="0.00163 0.00211 0.00122 -0 5e-05 -0"/>
          <joint name="zarm_r2_joint" class="arm2" range="-2.0944 0.3491"/>
          <body name="zarm_r3_link" pos="0 -0 0">
            <inertial pos="0.00628 -0.00107 -0.20878" mass="1.65" fullinertia="0.00815 0.00828 0.00206 4e-05 0.00085 -0.00014"/>
            <joint name="zarm_r3_joint" class="arm3" range="-1.5708 1.5708"/>
            <geom name="zarm_r3_col0" type="capsule" size="0.04" fromto="0 0 -0.03 0.01 0 -0.26"/>
            <body name="zarm_r4_link" pos="0.02 -0 -0.2837">
              <inertial pos="-0.01611 -0.00143 -0.04857" mass="0.429" fullinertia="0.00135 0.00114 0.00083 -0 -0.0001 -0"/>
              <joint name="zarm_r4_joint" class="arm4" range="-2.618 0"/>
              <body name="zarm_r5_link" pos="-0.02 -0 -0.12704">
                <inertial pos="-0.00207 -0.00018 -0.05079" mass="0.61" fullinertia="0.00107 0.00146 0.00083 -0 -4e-05 -0"/>
                <joint name="zarm_r5_joint" class="arm5" range="-1.5708 1.5708"/>
                <geom name="zarm_r5_col0" type="capsule" size="0.035" fromto="0 0 0 0 0 -0.09"/>
                <body name="zarm_r6_link" pos="0 0 -0.10646">
                  <inertial pos="-0.00111 -0.00335 -0.01335" mass="0.331" fullinertia="0.00022 0.00027 0.00028 -0 0 -0"/>
                  <joint name="zarm_r6_joint" class="arm6" range="-0.6981 1.309"/>
                  <body name="zarm_r7_link" pos="0 -0 -0.021">
                    <inertial pos="0.00186 -0.01014 -0.09044" mass="0.64" fullinertia="0.00069 0.00068 0.00012 -1e-05 2e-05 5e-05"/>
                    <joint name="zarm_r7_joint" class="arm7" range="-0.6981 0.6981"/>
                    <geom name="zarm_r7_col0" type="box" size="0.03 0.04 0.07" pos="0 0 -0.08"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
      <body name="zhead_1_link" pos="-0.0185 0 0.6014">
        <inertial pos="2e-05 0.00605 -0.01052" mass="0.35" fullinertia="7e-05 5e-05 5e-05 0 0 0"/>
        <joint name="zhead_1_joint" class="head1" range="-1.5708 1.5708"/>
        <body name="zhead_2_link" pos="0 0 0">
          <inertial pos="0.02648 -0.00142 0.10674" mass="0.5492" fullinertia="0.00346 0.00348 0.00222 -3e-05 0.00017 -7e-05"/>
          <joint name="zhead_2_joint" class="head2" range="-0.5236 0.5236"/>
          <geom name="zhead_2_col0" type="sphere" size="0.1" pos="0.03 0 0.1"/>
          <site name="depth_camera" pos="0.10242 -0.0475 0.12619" xyaxes="0.927185 0 -0.374604 0 1 0"/>
          <camera name="depth_camera" pos="0.10242 -0.0475 0.12619" xyaxes="-0 -1 -0 0.374604 0 0.927185" fovy="58.7155"/>
          <body name="camera_link" pos="0.10242 -0.0475 0.12619"><inertial pos="0 0 0" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/><geom name="camera_shell" class="decor" type="box" size="0.012 0.045 0.012" rgba="0.1 0.1 0.1 1"/></body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position name="leg_l1" joint="leg_l1_joint" kp="100" kv="4" ctrlrange="-0.3142 0.6632" forcerange="-180 180"/>
    <position name="leg_l2" joint="leg_l2_joint" kp="100" kv="4" ctrlrange="-0.8727 0.7854" forcerange="-100 100"/>
    <position name="leg_l3" joint="leg_l3_joint" kp="100" kv="4" ctrlrange="-2.0071 1.5708" forcerange="-100 100"/>
    <position name="leg_l4" joint="leg_l4_joint" kp="150" kv="8" ctrlrange="0 2.5307" forcerange="-180 180"/>
    <position name="leg_l5" joint="leg_l5_joint" kp="40" kv="4" ctrlrange="-0.8727 0.3491" forcerange="-72 72"/>
    <position name="leg_l6" joint="leg_l6_joint" kp="40" kv="4" ctrlrange="-0.2618 0.2618" forcerange="-36 36"/>
    <position name="leg_r1" joint="leg_r1_joint" kp="100" kv="4" ctrlrange="-0.6632 0.3142" forcerange="-180 180"/>
    <position name="leg_r2" joint="leg_r2_joint" kp="100" kv="4" ctrlrange="-0.7854 0.8727" forcerange="-100 100"/>
    <position name="leg_r3" joint="leg_r3_joint" kp="100" kv="4" ctrlrange="-2.0071 1.5708" forcerange="-100 100"/>
    <position name="leg_r4" joint="leg_r4_joint" kp="150" kv="8" ctrlrange="0 2.5307" forcerange="-180 180"/>
    <position name="leg_r5" joint="leg_r5_joint" kp="40" kv="4" ctrlrange="-0.8727 0.3491" forcerange="-72 72"/>
    <position name="leg_r6" joint="leg_r6_joint" kp="40" kv="4" ctrlrange="-0.2618 0.2618" forcerange="-36 36"/>
    <position name="zarm_l1" joint="zarm_l1_joint" kp="30" kv="3" ctrlrange="-3.1416 1.5708" forcerange="-100 100"/>
    <position name="zarm_l2" joint="zarm_l2_joint" kp="30" kv="3" ctrlrange="-0.3491 2.0944" forcerange="-50 50"/>
    <position name="zarm_l3" joint="zarm_l3_joint" kp="30" kv="3" ctrlrange="-1.5708 1.5708" forcerange="-36 36"/>
    <position name="zarm_l4" joint="zarm_l4_joint" kp="20" kv="3" ctrlrange="-2.618 0" forcerange="-50 50"/>
    <position name="zarm_l5" joint="zarm_l5_joint" kp="10" kv="3" ctrlrange="-1.5708 1.5708" forcerange="-12 12"/>
    <position name="zarm_l6" joint="zarm_l6_joint" kp="10" kv="3" ctrlrange="-1.309 0.6981" forcerange="-12 12"/>
    <position name="zarm_l7" joint="zarm_l7_joint" kp="10" kv="3" ctrlrange="-0.6981 0.6981" forcerange="-12 12"/>
    <position name="zarm_r1" joint="zarm_r1_joint" kp="30" kv="3" ctrlrange="-3.1416 1.5708" forcerange="-100 100"/>
    <position name="zarm_r2" joint="zarm_r2_joint" kp="30" kv="3" ctrlrange="-2.0944 0.3491" forcerange="-50 50"/>
    <position name="zarm_r3" joint="zarm_r3_joint" kp="30" kv="3" ctrlrange="-1.5708 1.5708" forcerange="-36 36"/>
    <position name="zarm_r4" joint="zarm_r4_joint" kp="20" kv="3" ctrlrange="-2.618 0" forcerange="-50 50"/>
    <position name="zarm_r5" joint="zarm_r5_joint" kp="10" kv="3" ctrlrange="-1.5708 1.5708" forcerange="-12 12"/>
    <position name="zarm_r6" joint="zarm_r6_joint" kp="10" kv="3" ctrlrange="-0.6981 1.309" forcerange="-12 12"/>
    <position name="zarm_r7" joint="zarm_r7_joint" kp="10" kv="3" ctrlrange="-0.6981 0.6981" forcerange="-12 12"/>
    <position name="zhead_1" joint="zhead_1_joint" kp="15" kv="0.5" ctrlrange="-1.5708 1.5708" forcerange="-1.5 1.5"/>
    <position name="zhead_2" joint="zhead_2_joint" kp="15" kv="0.5" ctrlrange="-0.5236 0.5236" forcerange="-12 12"/>
  </actuator>
  <sensor>
    <gyro name="imu_gyro" site="imu"/>
    <accelerometer name="imu_acc" site="imu"/>
    <framequat name="imu_quat" objtype="site" objname="imu"/>
    <velocimeter name="imu_vel" site="imu"/>
    <touch name="l_foot_force" site="l_foot_touch"/>
    <touch name="r_foot_force" site="r_foot_touch"/>
    <framepos name="l_foot_pos" objtype="site" objname="l_foot"/>
    <framepos name="r_foot_pos" objtype="site" objname="r_foot"/>
    <framelinvel name="l_foot_vel" objtype="site" objname="l_foot"/>
    <framelinvel name="r_foot_vel" objtype="site" objname="r_foot"/>
  </sensor>
  <keyframe>
    <key name="home" qpos="0 0 0.861534 0.999688 -0 0.0249974 0 0 0 -0.27 0.52 -0.3 0 0 0 -0.27 0.52 -0.3 0 0.26 0 0 -0.52 0 0 0 0.26 0 0 -0.52 0 0 0 0 0" ctrl="0 0 -0.27 0.52 -0.3 0 0 0 -0.27 0.52 -0.3 0 0.26 0 0 -0.52 0 0 0 0.26 0 0 -0.52 0 0 0 0 0"/>
  </keyframe>
</mujoco>
