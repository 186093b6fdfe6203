<?xml version="1.0"?>
<package format="2">
  <name>ffc_twin_models</name>
  <version>0.1.0</version>
  <description>Models of the ffc-twin station: 6-DoF arm, gripper with tactile pad, FFC, socket.</description>
  <maintainer email="ffc-twin@example.invalid">ffc-twin</maintainer>
  <license>MIT</license>
</package>
