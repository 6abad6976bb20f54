<?xml version="1.0"?>
<!--
  Franka Panda poking arm: ATI Gamma-like force-torque sensor and poker mount on the flange.
  Part of scope_torch (robots/README.md describes the frames). Kinematic, joint-limit and arm
  inertial figures: Franka Emika franka_ros / franka_description (Apache-2.0). Collision and
  visual geometry: primitives (capsules = cylinder + two end spheres of the same radius,
  boxes, cylinders) fitted to Franka's collision meshes; no meshes are needed.
  Generated once by a script; edit the figures consistently if you change them.
-->
<robot name="panda_poker">
  <material name="panda_white"><color rgba="0.9 0.9 0.9 1"/></material>
  <material name="panda_grey"><color rgba="0.3 0.3 0.3 1"/></material>
  <material name="printed"><color rgba="0.2 0.4 0.8 1"/></material>
  <link name="panda_link0">
    <!-- panda_link0_box0 -->
    <visual>
      <origin xyz="-0.041 0 0.07" rpy="0 0 0"/>
      <geometry>
        <box size="0.226 0.19 0.14"/>
      </geometry>
      <material name="panda_grey"/>
    </visual>
    <!-- panda_link0_box0 -->
    <collision>
      <origin xyz="-0.041 0 0.07" rpy="0 0 0"/>
      <geometry>
        <box size="0.226 0.19 0.14"/>
      </geometry>
    </collision>
    <inertial>
      <origin xyz="-0.041018 -0.00014 0.049974" rpy="0 0 0"/>
      <mass value="0.629769"/>
      <inertia ixx="0.00315" ixy="8.2904e-07" ixz="0.00015" iyy="0.00388" iyz="8.2299e-06" izz="0.004285"/>
    </inertial>
  </link>
  <link name="panda_link1">
    <!-- panda_link1_capsule0 -->
    <visual>
      <origin xyz="0.001 -0.0275 -0.0685" rpy="0.3625442372645076 0.012895802692073495 0.002363626939637719"/>
      <geometry>
        <cylinder radius="0.076" length="0.15509352017411945"/>
      </geometry>
      <material name="panda_white"/>
    </visual>
    <!-- panda_link1_capsule0_end_a -->
    <visual>
      <origin xyz="0 0 -0.141" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.076"/>
      </geometry>
      <material name="panda_white"/>
    </visual>
    <!-- panda_link1_capsule0_end_b -->
    <visual>
      <origin xyz="0.002 -0.055 0.004" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.076"/>
      </geometry>
      <material name="panda_white"/>
    </visual>
    <!-- panda_link1_capsule0 -->
    <collision>
      <origin xyz="0.001 -0.0275 -0.0685" rpy="0.3625442372645076 0.012895802692073495 0.002363626939637719"/>
      <geometry>
        <cylinder radius="0.076" length="0.15509352017411945"/>
      </geometry>
    </collision>
    <!-- panda_link1_capsule0_end_a -->
    <collision>
      <origin xyz="0 0 -0.141" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.076"/>
      </geometry>
    </collision>
    <!-- panda_link1_capsule0_end_b -->
    <collision>
      <origin xyz="0.002 -0.055 0.004" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.076"/>
      </geometry>
    </collision>
    <inertial>
      <origin xyz="0.003875 0.002081 -0.04762" rpy="0 0 0"/>
      <mass value="4.970684"/>
      <inertia ixx="0.70337" ixy="-0.000139" ixz="0.006772" iyy="0.70661" iyz="0.019169" izz="0.009117"/>
    </inertial>
  </link>
  <link name="panda_link2">
    <!-- panda_link2_capsule0 -->
    <visual>
      <origin xyz="0 -0.07 0.027" rpy="1.9295669970654687 0 0"/>
      <geometry>
        <cylinder radius="0.076" length="0.15379206741571555"/>
      </geometry>
      <material name="panda_white"/>
    </visual>
    <!-- panda_link2_capsule0_end_a -->
    <visual>
      <origin xyz="0 0.002 0.054" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.076"/>
      </geometry>
      <material name="panda_white"/>
    </visual>
    <!-- panda_link2_capsule0_end_b -->
    <visual>
      <origin xyz="0 -0.142 0" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.076"/>
      </geometry>
      <material name="panda_white"/>
    </visual>
    <!-- panda_link2_capsule0 -->
    <collision>
      <origin xyz="0 -0.07 0.027" rpy="1.9295669970654687 0 0"/>
      <geometry>
        <cylinder radius="0.076" length="0.15379206741571555"/>
      </geometry>
    </collision>
    <!-- panda_link2_capsule0_end_a -->
    <collision>
      <origin xyz="0 0.002 0.054" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.076"/>
      </geometry>
    </collision>
    <!-- panda_link2_capsule0_end_b -->
    <collision>
      <origin xyz="0 -0.142 0" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.076"/>
      </geometry>
    </collision>
    <inertial>
      <origin xyz="-0.003141 -0.02872 0.003495" rpy="0 0 0"/>
      <mass value="0.646926"/>
      <inertia ixx="0.007962" ixy="-0.003925" ixz="0.010254" iyy="0.02811" iyz="0.000704" izz="0.025995"/>
    </inertial>
  </link>
  <link name="panda_link3">
    <!-- panda_link3_capsule0 -->
    <visual>
      <origin xyz="0.042 0.0215 -0.04" rpy="2.658623777733232 -0.7248133333065795 -1.9894313062279014"/>
      <geometry>
        <cylinder radius="0.069" length="0.12368104139276966"/>
      </geometry>
      <material name="panda_white"/>
    </visual>
    <!-- panda_link3_capsule0_end_a -->
    <visual>
      <origin xyz="0.083 0.043 0.001" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.069"/>
      </geometry>
      <material name="panda_white"/>
    </visual>
    <!-- panda_link3_capsule0_end_b -->
    <visual>
      <origin xyz="0.001 0 -0.081" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.069"/>
      </geometry>
      <material name="panda_white"/>
    </visual>
    <!-- panda_link3_capsule0 -->
    <collision>
      <origin xyz="0.042 0.0215 -0.04" rpy="2.658623777733232 -0.7248133333065795 -1.9894313062279014"/>
      <geometry>
        <cylinder radius="0.069" length="0.12368104139276966"/>
      </geometry>
    </collision>
    <!-- panda_link3_capsule0_end_a -->
    <collision>
      <origin xyz="0.083 0.043 0.001" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.069"/>
      </geometry>
    </collision>
    <!-- panda_link3_capsule0_end_b -->
    <collision>
      <origin xyz="0.001 0 -0.081" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.069"/>
      </geometry>
    </collision>
    <inertial>
      <origin xyz="0.027518 0.039252 -0.066502" rpy="0 0 0"/>
      <mass value="3.228604"/>
      <inertia ixx="0.037242" ixy="-0.004761" ixz="-0.011396" iyy="0.036155" iyz="-0.012805" izz="0.01083"/>
    </inertial>
  </link>
  <link name="panda_link4">
    <!-- panda_link4_capsule0 -->
    <visual>
      <origin xyz="-0.041 0.042 0.0215" rpy="-2.0439223249255654 -0.7153955574008201 1.0972894006657143"/>
      <geometry>
        <cylinder radius="0.069" length="0.12501599897613105"/>
      </geometry>
      <material name="panda_white"/>
    </visual>
    <!-- panda_link4_capsule0_end_a -->
    <visual>
      <origin xyz="0 0 0.043" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.069"/>
      </geometry>
      <material name="panda_white"/>
    </visual>
    <!-- panda_link4_capsule0_end_b -->
    <visual>
      <origin xyz="-0.082 0.084 0" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.069"/>
      </geometry>
      <material name="panda_white"/>
    </visual>
    <!-- panda_link4_capsule0 -->
    <collision>
      <origin xyz="-0.041 0.042 0.0215" rpy="-2.0439223249255654 -0.7153955574008201 1.0972894006657143"/>
      <geometry>
        <cylinder radius="0.069" length="0.12501599897613105"/>
      </geometry>
    </collision>
    <!-- panda_link4_capsule0_end_a -->
    <collision>
      <origin xyz="0 0 0.043" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.069"/>
      </geometry>
    </collision>
    <!-- panda_link4_capsule0_end_b -->
    <collision>
      <origin xyz="-0.082 0.084 0" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.069"/>
      </geometry>
    </collision>
    <inertial>
      <origin xyz="-0.05317 0.104419 0.027454" rpy="0 0 0"/>
      <mass value="3.587895"/>
      <inertia ixx="0.025853" ixy="0.007796" ixz="-0.001332" iyy="0.019552" iyz="0.008641" izz="0.028323"/>
    </inertial>
  </link>
  <link name="panda_link5">
    <!-- panda_link5_capsule0 -->
    <visual>
      <origin xyz="0 0.038 -0.117" rpy="2.9282240114379854 0 0"/>
      <geometry>
        <cylinder radius="0.068" length="0.24556872765073323"/>
      </geometry>
      <material name="panda_white"/>
    </visual>
    <!-- panda_link5_capsule0_end_a -->
    <visual>
      <origin xyz="0 0.064 0.003" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.068"/>
      </geometry>
      <material name="panda_white"/>
    </visual>
    <!-- panda_link5_capsule0_end_b -->
    <visual>
      <origin xyz="0 0.012 -0.237" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.068"/>
      </geometry>
      <material name="panda_white"/>
    </visual>
    <!-- panda_link5_capsule0 -->
    <collision>
      <origin xyz="0 0.038 -0.117" rpy="2.9282240114379854 0 0"/>
      <geometry>
        <cylinder radius="0.068" length="0.24556872765073323"/>
      </geometry>
    </collision>
    <!-- panda_link5_capsule0_end_a -->
    <collision>
      <origin xyz="0 0.064 0.003" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.068"/>
      </geometry>
    </collision>
    <!-- panda_link5_capsule0_end_b -->
    <collision>
      <origin xyz="0 0.012 -0.237" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.068"/>
      </geometry>
    </collision>
    <inertial>
      <origin xyz="-0.011953 0.041065 -0.038437" rpy="0 0 0"/>
      <mass value="1.225946"/>
      <inertia ixx="0.035549" ixy="-0.002117" ixz="-0.004037" iyy="0.029474" iyz="0.000229" izz="0.008627"/>
    </inertial>
  </link>
  <link name="panda_link6">
    <!-- panda_link6_capsule0 -->
    <visual>
      <origin xyz="0.043 -0.006 0.003" rpy="-1.428899272190733 -1.1766201348408065 1.0490444495202134"/>
      <geometry>
        <cylinder radius="0.064" length="0.07364781055808788"/>
      </geometry>
      <material name="panda_white"/>
    </visual>
    <!-- panda_link6_capsule0_end_a -->
    <visual>
      <origin xyz="0.077 -0.02 0.001" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.064"/>
      </geometry>
      <material name="panda_white"/>
    </visual>
    <!-- panda_link6_capsule0_end_b -->
    <visual>
      <origin xyz="0.009 0.008 0.005" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.064"/>
      </geometry>
      <material name="panda_white"/>
    </visual>
    <!-- panda_link6_capsule0 -->
    <collision>
      <origin xyz="0.043 -0.006 0.003" rpy="-1.428899272190733 -1.1766201348408065 1.0490444495202134"/>
      <geometry>
        <cylinder radius="0.064" length="0.07364781055808788"/>
      </geometry>
    </collision>
    <!-- panda_link6_capsule0_end_a -->
    <collision>
      <origin xyz="0.077 -0.02 0.001" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.064"/>
      </geometry>
    </collision>
    <!-- panda_link6_capsule0_end_b -->
    <collision>
      <origin xyz="0.009 0.008 0.005" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.064"/>
      </geometry>
    </collision>
    <!-- panda_link6_capsule1 -->
    <visual>
      <origin xyz="0.0815 0.0475 0.0035" rpy="2.356194490192345 1.1572165523422686 2.011291307149415"/>
      <geometry>
        <cylinder radius="0.047" length="0.03167017524422623"/>
      </geometry>
      <material name="panda_white"/>
    </visual>
    <!-- panda_link6_capsule1_end_a -->
    <visual>
      <origin xyz="0.067 0.052 0.008" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.047"/>
      </geometry>
      <material name="panda_white"/>
    </visual>
    <!-- panda_link6_capsule1_end_b -->
    <visual>
      <origin xyz="0.096 0.043 -0.001" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.047"/>
      </geometry>
      <material name="panda_white"/>
    </visual>
    <!-- panda_link6_capsule1 -->
    <collision>
      <origin xyz="0.0815 0.0475 0.0035" rpy="2.356194490192345 1.1572165523422686 2.011291307149415"/>
      <geometry>
        <cylinder radius="0.047" length="0.03167017524422623"/>
      </geometry>
    </collision>
    <!-- panda_link6_capsule1_end_a -->
    <collision>
      <origin xyz="0.067 0.052 0.008" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.047"/>
      </geometry>
    </collision>
    <!-- panda_link6_capsule1_end_b -->
    <collision>
      <origin xyz="0.096 0.043 -0.001" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.047"/>
      </geometry>
    </collision>
    <inertial>
      <origin xyz="0.060149 -0.014117 -0.010517" rpy="0 0 0"/>
      <mass value="1.666555"/>
      <inertia ixx="0.001964" ixy="0.000109" ixz="-0.001158" iyy="0.004354" iyz="0.000341" izz="0.005433"/>
    </inertial>
  </link>
  <link name="panda_link7">
    <!-- panda_link7_capsule0 -->
    <visual>
      <origin xyz="0.014 0.014 0.077" rpy="-1.363300100359694 0.7745572056174178 -0.6392065774876803"/>
      <geometry>
        <cylinder radius="0.05" length="0.054332310828824504"/>
      </geometry>
      <material name="panda_white"/>
    </visual>
    <!-- panda_link7_capsule0_end_a -->
    <visual>
      <origin xyz="-0.005 -0.005 0.073" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.05"/>
      </geometry>
      <material name="panda_white"/>
    </visual>
    <!-- panda_link7_capsule0_end_b -->
    <visual>
      <origin xyz="0.033 0.033 0.081" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.05"/>
      </geometry>
      <material name="panda_white"/>
    </visual>
    <!-- panda_link7_capsule0 -->
    <collision>
      <origin xyz="0.014 0.014 0.077" rpy="-1.363300100359694 0.7745572056174178 -0.6392065774876803"/>
      <geometry>
        <cylinder radius="0.05" length="0.054332310828824504"/>
      </geometry>
    </collision>
    <!-- panda_link7_capsule0_end_a -->
    <collision>
      <origin xyz="-0.005 -0.005 0.073" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.05"/>
      </geometry>
    </collision>
    <!-- panda_link7_capsule0_end_b -->
    <collision>
      <origin xyz="0.033 0.033 0.081" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.05"/>
      </geometry>
    </collision>
    <inertial>
      <origin xyz="0.010517 -0.004252 0.061597" rpy="0 0 0"/>
      <mass value="0.735522"/>
      <inertia ixx="0.012516" ixy="-0.000428" ixz="-0.001196" iyy="0.010027" iyz="-0.000741" izz="0.004815"/>
    </inertial>
  </link>
  <joint name="panda_joint1" type="revolute">
    <parent link="panda_link0"/>
    <child link="panda_link1"/>
    <origin xyz="0 0 0.333" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" effort="87" velocity="2.175"/>
    <dynamics damping="0.003" friction="0.0"/>
  </joint>
  <joint name="panda_joint2" type="revolute">
    <parent link="panda_link1"/>
    <child link="panda_link2"/>
    <origin xyz="0 0 0" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.7628" upper="1.7628" effort="87" velocity="2.175"/>
    <dynamics damping="0.003" friction="0.0"/>
  </joint>
  <joint name="panda_joint3" type="revolute">
    <parent link="panda_link2"/>
    <child link="panda_link3"/>
    <origin xyz="0 -0.316 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" effort="87" velocity="2.175"/>
    <dynamics damping="0.003" friction="0.0"/>
  </joint>
  <joint name="panda_joint4" type="revolute">
    <parent link="panda_link3"/>
    <child link="panda_link4"/>
    <origin xyz="0.0825 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.0718" upper="-0.0698" effort="87" velocity="2.175"/>
    <dynamics damping="0.003" friction="0.0"/>
  </joint>
  <joint name="panda_joint5" type="revolute">
    <parent link="panda_link4"/>
    <child link="panda_link5"/>
    <origin xyz="-0.0825 0.384 0" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" effort="12" velocity="2.61"/>
    <dynamics damping="0.003" friction="0.0"/>
  </joint>
  <joint name="panda_joint6" type="revolute">
    <parent link="panda_link5"/>
    <child link="panda_link6"/>
    <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.0175" upper="3.7525" effort="12" velocity="2.61"/>
    <dynamics damping="0.003" friction="0.0"/>
  </joint>
  <joint name="panda_joint7" type="revolute">
    <parent link="panda_link6"/>
    <child link="panda_link7"/>
    <origin xyz="0.088 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" effort="12" velocity="2.61"/>
    <dynamics damping="0.003" friction="0.0"/>
  </joint>
  <!-- flange: 0.107 m along panda_link7 z -->
  <link name="panda_link8"/>
  <joint name="panda_joint8" type="fixed">
    <parent link="panda_link7"/>
    <child link="panda_link8"/>
    <origin xyz="0 0 0.107" rpy="0 0 0"/>
  </joint>
  <!-- ATI Gamma-like F/T sensor body on the flange (same yaw as the Franka Hand) -->
  <link name="ft_sensor_body">
    <!-- ft_sensor_body_cylinder0 -->
    <visual>
      <origin xyz="0 0 0.01665" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.0377" length="0.0333"/>
      </geometry>
      <material name="panda_grey"/>
    </visual>
    <!-- ft_sensor_body_cylinder0 -->
    <collision>
      <origin xyz="0 0 0.01665" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.0377" length="0.0333"/>
      </geometry>
    </collision>
    <inertial>
      <origin xyz="0 0 0.01665" rpy="0 0 0"/>
      <mass value="0.255"/>
      <inertia ixx="0.00011417115" ixy="0" ixz="0" iyy="0.00011417115" iyz="0" izz="0.00018121447499999996"/>
    </inertial>
  </link>
  <joint name="ft_sensor_mount_joint" type="fixed">
    <parent link="panda_link8"/>
    <child link="ft_sensor_body"/>
    <origin xyz="0 0 0" rpy="0 0 -0.7853981633974483"/>
  </joint>
  <!-- measurement frame: centre of the sensor's tool-side face -->
  <link name="ft_sensor"/>
  <joint name="ft_sensor_joint" type="fixed">
    <parent link="ft_sensor_body"/>
    <child link="ft_sensor"/>
    <origin xyz="0 0 0.0333" rpy="0 0 0"/>
  </joint>
  <!-- 3D-printed poker mount plate on the sensor's tool side -->
  <link name="poker_mount">
    <!-- poker_mount_cylinder0 -->
    <visual>
      <origin xyz="0 0 0.005" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.03" length="0.01"/>
      </geometry>
      <material name="printed"/>
    </visual>
    <!-- poker_mount_cylinder0 -->
    <collision>
      <origin xyz="0 0 0.005" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.03" length="0.01"/>
      </geometry>
    </collision>
    <inertial>
      <origin xyz="0 0 0.005" rpy="0 0 0"/>
      <mass value="0.03"/>
      <inertia ixx="7e-06" ixy="0" ixz="0" iyy="7e-06" iyz="0" izz="1.35e-05"/>
    </inertial>
  </link>
  <joint name="poker_mount_joint" type="fixed">
    <parent link="ft_sensor"/>
    <child link="poker_mount"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <!-- end-effector frame E: centre of the poker's mounting disk (disk in the x-z plane, rod along +z) -->
  <link name="panda_ee"/>
  <joint name="panda_ee_joint" type="fixed">
    <parent link="poker_mount"/>
    <child link="panda_ee"/>
    <origin xyz="0 0 0.025" rpy="0 0 0"/>
  </joint>
</robot>
