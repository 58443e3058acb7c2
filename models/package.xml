<?xml version="1.0"?>
<package format="2">
  <name>ptsf_drake</name>
  <version>0.4.0</version>
  <description>
    Models for ptsf_drake: Baxter's right arm (kinematics and inertias of the
    published Baxter description, primitive visual geometry).
  </description>
  <maintainer email="ptsf-drake@example.invalid">ptsf_drake developers</maintainer>
  <license>BSD-3-Clause</license>
</package>
