<?xml version="1.0" encoding="UTF-8"?>
<!-- crossroad: lane-preserving connections only (lane 0->0, 1->1); no turnarounds. -->
<connections>
    <!-- C: from every arm straight, left and right -->
    <connection from="N_in" to="E_out" fromLane="0" toLane="0"/>
    <connection from="N_in" to="E_out" fromLane="1" toLane="1"/>
    <connection from="N_in" to="S_out" fromLane="0" toLane="0"/>
    <connection from="N_in" to="S_out" fromLane="1" toLane="1"/>
    <connection from="N_in" to="W_out" fromLane="0" toLane="0"/>
    <connection from="N_in" to="W_out" fromLane="1" toLane="1"/>
    <connection from="E_in" to="N_out" fromLane="0" toLane="0"/>
    <connection from="E_in" to="N_out" fromLane="1" toLane="1"/>
    <connection from="E_in" to="S_out" fromLane="0" toLane="0"/>
    <connection from="E_in" to="S_out" fromLane="1" toLane="1"/>
    <connection from="E_in" to="W_out" fromLane="0" toLane="0"/>
    <connection from="E_in" to="W_out" fromLane="1" toLane="1"/>
    <connection from="S_in" to="N_out" fromLane="0" toLane="0"/>
    <connection from="S_in" to="N_out" fromLane="1" toLane="1"/>
    <connection from="S_in" to="E_out" fromLane="0" toLane="0"/>
    <connection from="S_in" to="E_out" fromLane="1" toLane="1"/>
    <connection from="S_in" to="W_out" fromLane="0" toLane="0"/>
    <connection from="S_in" to="W_out" fromLane="1" toLane="1"/>
    <connection from="W_in" to="N_out" fromLane="0" toLane="0"/>
    <connection from="W_in" to="N_out" fromLane="1" toLane="1"/>
    <connection from="W_in" to="E_out" fromLane="0" toLane="0"/>
    <connection from="W_in" to="E_out" fromLane="1" toLane="1"/>
    <connection from="W_in" to="S_out" fromLane="0" toLane="0"/>
    <connection from="W_in" to="S_out" fromLane="1" toLane="1"/>
    <!-- arm ends: arm -> ring (right), ring -> arm (right), ring -> ring (through).
         The right turns have custom shapes: straight - circular arc - straight fillets between the lane ends
         netconvert computes (largest radius that fits), because netconvert's own bezier for these ~110 deg turns
         onto the curved ring is too tight for the model car (min radius ~0.64 m on lane 0). -->
    <connection from="N_out" to="ring_NE" fromLane="0" toLane="0" shape="0.75,4.4064 0.75,4.582 0.7618,4.7263 0.797,4.8667 0.8546,4.9995 0.933,5.1211 1.0302,5.2283 1.1436,5.3183 1.2701,5.3886 1.4064,5.4373 1.5488,5.4632 1.6935,5.4656 1.8367,5.4443 1.9745,5.4"/>
    <connection from="N_out" to="ring_NE" fromLane="1" toLane="1" shape="0.25,4.4064 0.25,4.6326 0.2582,4.7809 0.2827,4.9273 0.3231,5.0702 0.3791,5.2077 0.4498,5.3383 0.5345,5.4602 0.6322,5.5721 0.7415,5.6726 0.8613,5.7604 0.99,5.8344 1.1261,5.8939 1.2679,5.938 1.4137,5.9662 1.5617,5.9781 1.7101,5.9737 1.8571,5.953 2.001,5.9162"/>
    <connection from="ring_WN" to="N_in" fromLane="0" toLane="0" shape="-1.9745,5.4 -1.8367,5.4443 -1.6935,5.4656 -1.5488,5.4632 -1.4064,5.4373 -1.2701,5.3886 -1.1436,5.3183 -1.0302,5.2283 -0.933,5.1211 -0.8546,4.9995 -0.797,4.8667 -0.7618,4.7263 -0.75,4.582 -0.75,4.4064"/>
    <connection from="ring_WN" to="N_in" fromLane="1" toLane="1" shape="-2.001,5.9162 -1.8571,5.953 -1.7101,5.9737 -1.5617,5.9781 -1.4137,5.9662 -1.2679,5.938 -1.1261,5.8939 -0.99,5.8344 -0.8613,5.7604 -0.7415,5.6726 -0.6322,5.5721 -0.5345,5.4602 -0.4498,5.3383 -0.3791,5.2077 -0.3231,5.0702 -0.2827,4.9273 -0.2582,4.7809 -0.25,4.6326 -0.25,4.4064"/>
    <connection from="ring_WN" to="ring_NE" fromLane="0" toLane="0"/>
    <connection from="ring_WN" to="ring_NE" fromLane="1" toLane="1"/>
    <connection from="E_out" to="ring_ES" fromLane="0" toLane="0" shape="4.4064,-0.75 4.582,-0.75 4.7263,-0.7618 4.8667,-0.797 4.9995,-0.8546 5.1211,-0.933 5.2283,-1.0302 5.3183,-1.1436 5.3886,-1.2701 5.4373,-1.4064 5.4632,-1.5488 5.4656,-1.6935 5.4443,-1.8367 5.4,-1.9745"/>
    <connection from="E_out" to="ring_ES" fromLane="1" toLane="1" shape="4.4064,-0.25 4.6326,-0.25 4.7809,-0.2582 4.9273,-0.2827 5.0702,-0.3231 5.2077,-0.3791 5.3383,-0.4498 5.4602,-0.5345 5.5721,-0.6322 5.6726,-0.7415 5.7604,-0.8613 5.8344,-0.99 5.8939,-1.1261 5.938,-1.2679 5.9662,-1.4137 5.9781,-1.5617 5.9737,-1.7101 5.953,-1.8571 5.9162,-2.001"/>
    <connection from="ring_NE" to="E_in" fromLane="0" toLane="0" shape="5.4,1.9745 5.4443,1.8367 5.4656,1.6935 5.4632,1.5488 5.4373,1.4064 5.3886,1.2701 5.3183,1.1436 5.2283,1.0302 5.1211,0.933 4.9995,0.8546 4.8667,0.797 4.7263,0.7618 4.582,0.75 4.4064,0.75"/>
    <connection from="ring_NE" to="E_in" fromLane="1" toLane="1" shape="5.9162,2.001 5.953,1.8571 5.9737,1.7101 5.9781,1.5617 5.9662,1.4137 5.938,1.2679 5.8939,1.1261 5.8344,0.99 5.7604,0.8613 5.6726,0.7415 5.5721,0.6322 5.4602,0.5345 5.3383,0.4498 5.2077,0.3791 5.0702,0.3231 4.9273,0.2827 4.7809,0.2582 4.6326,0.25 4.4064,0.25"/>
    <connection from="ring_NE" to="ring_ES" fromLane="0" toLane="0"/>
    <connection from="ring_NE" to="ring_ES" fromLane="1" toLane="1"/>
    <connection from="S_out" to="ring_SW" fromLane="0" toLane="0" shape="-0.75,-4.4064 -0.75,-4.582 -0.7618,-4.7263 -0.797,-4.8667 -0.8546,-4.9995 -0.933,-5.1211 -1.0302,-5.2283 -1.1436,-5.3183 -1.2701,-5.3886 -1.4064,-5.4373 -1.5488,-5.4632 -1.6935,-5.4656 -1.8367,-5.4443 -1.9745,-5.4"/>
    <connection from="S_out" to="ring_SW" fromLane="1" toLane="1" shape="-0.25,-4.4064 -0.25,-4.6326 -0.2582,-4.7809 -0.2827,-4.9273 -0.3231,-5.0702 -0.3791,-5.2077 -0.4498,-5.3383 -0.5345,-5.4602 -0.6322,-5.5721 -0.7415,-5.6726 -0.8613,-5.7604 -0.99,-5.8344 -1.1261,-5.8939 -1.2679,-5.938 -1.4137,-5.9662 -1.5617,-5.9781 -1.7101,-5.9737 -1.8571,-5.953 -2.001,-5.9162"/>
    <connection from="ring_ES" to="S_in" fromLane="0" toLane="0" shape="1.9745,-5.4 1.8367,-5.4443 1.6935,-5.4656 1.5488,-5.4632 1.4064,-5.4373 1.2701,-5.3886 1.1436,-5.3183 1.0302,-5.2283 0.933,-5.1211 0.8546,-4.9995 0.797,-4.8667 0.7618,-4.7263 0.75,-4.582 0.75,-4.4064"/>
    <connection from="ring_ES" to="S_in" fromLane="1" toLane="1" shape="2.001,-5.9162 1.8571,-5.953 1.7101,-5.9737 1.5617,-5.9781 1.4137,-5.9662 1.2679,-5.938 1.1261,-5.8939 0.99,-5.8344 0.8613,-5.7604 0.7415,-5.6726 0.6322,-5.5721 0.5345,-5.4602 0.4498,-5.3383 0.3791,-5.2077 0.3231,-5.0702 0.2827,-4.9273 0.2582,-4.7809 0.25,-4.6326 0.25,-4.4064"/>
    <connection from="ring_ES" to="ring_SW" fromLane="0" toLane="0"/>
    <connection from="ring_ES" to="ring_SW" fromLane="1" toLane="1"/>
    <connection from="W_out" to="ring_WN" fromLane="0" toLane="0" shape="-4.4064,0.75 -4.582,0.75 -4.7263,0.7618 -4.8667,0.797 -4.9995,0.8546 -5.1211,0.933 -5.2283,1.0302 -5.3183,1.1436 -5.3886,1.2701 -5.4373,1.4064 -5.4632,1.5488 -5.4656,1.6935 -5.4443,1.8367 -5.4,1.9745"/>
    <connection from="W_out" to="ring_WN" fromLane="1" toLane="1" shape="-4.4064,0.25 -4.6326,0.25 -4.7809,0.2582 -4.9273,0.2827 -5.0702,0.3231 -5.2077,0.3791 -5.3383,0.4498 -5.4602,0.5345 -5.5721,0.6322 -5.6726,0.7415 -5.7604,0.8613 -5.8344,0.99 -5.8939,1.1261 -5.938,1.2679 -5.9662,1.4137 -5.9781,1.5617 -5.9737,1.7101 -5.953,1.8571 -5.9162,2.001"/>
    <connection from="ring_SW" to="W_in" fromLane="0" toLane="0" shape="-5.4,-1.9745 -5.4443,-1.8367 -5.4656,-1.6935 -5.4632,-1.5488 -5.4373,-1.4064 -5.3886,-1.2701 -5.3183,-1.1436 -5.2283,-1.0302 -5.1211,-0.933 -4.9995,-0.8546 -4.8667,-0.797 -4.7263,-0.7618 -4.582,-0.75 -4.4064,-0.75"/>
    <connection from="ring_SW" to="W_in" fromLane="1" toLane="1" shape="-5.9162,-2.001 -5.953,-1.8571 -5.9737,-1.7101 -5.9781,-1.5617 -5.9662,-1.4137 -5.938,-1.2679 -5.8939,-1.1261 -5.8344,-0.99 -5.7604,-0.8613 -5.6726,-0.7415 -5.5721,-0.6322 -5.4602,-0.5345 -5.3383,-0.4498 -5.2077,-0.3791 -5.0702,-0.3231 -4.9273,-0.2827 -4.7809,-0.2582 -4.6326,-0.25 -4.4064,-0.25"/>
    <connection from="ring_SW" to="ring_WN" fromLane="0" toLane="0"/>
    <connection from="ring_SW" to="ring_WN" fromLane="1" toLane="1"/>
</connections>
