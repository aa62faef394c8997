<?xml version="1.0" encoding="UTF-8"?>
<!-- oval: lane-preserving straight-through connections only. -->
<connections>
    <connection from="south" to="east" fromLane="0" toLane="0"/>
    <connection from="south" to="east" fromLane="1" toLane="1"/>
    <connection from="east" to="north" fromLane="0" toLane="0"/>
    <connection from="east" to="north" fromLane="1" toLane="1"/>
    <connection from="north" to="west" fromLane="0" toLane="0"/>
    <connection from="north" to="west" fromLane="1" toLane="1"/>
    <connection from="west" to="south" fromLane="0" toLane="0"/>
    <connection from="west" to="south" fromLane="1" toLane="1"/>
</connections>
