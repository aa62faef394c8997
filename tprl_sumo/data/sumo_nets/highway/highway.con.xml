<?xml version="1.0" encoding="UTF-8"?>
<!-- highway: lane-preserving straight-through connections only (vehicles change lanes on the edges). -->
<connections>
    <connection from="south" to="east" fromLane="0" toLane="0"/>
    <connection from="south" to="east" fromLane="1" toLane="1"/>
    <connection from="south" to="east" fromLane="2" toLane="2"/>
    <connection from="east" to="north" fromLane="0" toLane="0"/>
    <connection from="east" to="north" fromLane="1" toLane="1"/>
    <connection from="east" to="north" fromLane="2" toLane="2"/>
    <connection from="north" to="west" fromLane="0" toLane="0"/>
    <connection from="north" to="west" fromLane="1" toLane="1"/>
    <connection from="north" to="west" fromLane="2" toLane="2"/>
    <connection from="west" to="south" fromLane="0" toLane="0"/>
    <connection from="west" to="south" fromLane="1" toLane="1"/>
    <connection from="west" to="south" fromLane="2" toLane="2"/>
</connections>
