<?xml version="1.0" encoding="utf-8"?>
<!-- A small scene of our own (Mitsuba 3 XML, built-in shapes only, no mesh files): a room with a diffuse
     floor and walls, a rough gold sphere, a plastic cube, a glass sphere, an area light and a point light.
     Used by the README's `torch-restcv info` example and the docstrings of batch / dataset files. -->
<scene version="3.0.0">
    <integrator type="path">
        <integer name="max_depth" value="6"/>
    </integrator>
    <sensor type="perspective">
        <float name="fov" value="45"/>
        <transform name="to_world">
            <lookat origin="0, 1, 4.2" target="0, 0.9, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="16"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="128"/>
            <integer name="height" value="96"/>
        </film>
    </sensor>

    <bsdf type="diffuse" id="white"><rgb name="reflectance" value="0.7, 0.7, 0.7"/></bsdf>
    <bsdf type="diffuse" id="red"><rgb name="reflectance" value="0.6, 0.1, 0.1"/></bsdf>
    <bsdf type="diffuse" id="green"><rgb name="reflectance" value="0.1, 0.5, 0.15"/></bsdf>

    <shape type="rectangle" id="floor">
        <transform name="to_world"><scale value="2"/><rotate x="1" angle="-90"/></transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle" id="back">
        <transform name="to_world"><scale value="2"/><translate z="-2" y="2"/></transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle" id="ceiling">
        <transform name="to_world"><scale value="2"/><rotate x="1" angle="90"/><translate y="4"/></transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle" id="left">
        <transform name="to_world"><scale value="2"/><rotate y="1" angle="90"/><translate x="-2" y="2"/></transform>
        <ref id="red"/>
    </shape>
    <shape type="rectangle" id="right">
        <transform name="to_world"><scale value="2"/><rotate y="1" angle="-90"/><translate x="2" y="2"/></transform>
        <ref id="green"/>
    </shape>

    <shape type="sphere" id="gold_sphere">
        <point name="center" x="-0.8" y="0.6" z="-0.5"/>
        <float name="radius" value="0.6"/>
        <bsdf type="roughconductor">
            <string name="material" value="Au"/>
            <float name="alpha" value="0.15"/>
        </bsdf>
    </shape>
    <shape type="cube" id="plastic_cube">
        <transform name="to_world"><scale value="0.4"/><rotate y="1" angle="30"/><translate x="0.8" y="0.4" z="0.2"/></transform>
        <bsdf type="plastic"><rgb name="diffuse_reflectance" value="0.1, 0.2, 0.6"/></bsdf>
    </shape>
    <shape type="sphere" id="glass_sphere">
        <point name="center" x="0.2" y="0.35" z="0.9"/>
        <float name="radius" value="0.35"/>
        <bsdf type="dielectric"/>
    </shape>

    <shape type="rectangle" id="light">
        <transform name="to_world"><scale x="0.5" y="0.5" z="1"/><rotate x="1" angle="90"/><translate y="3.99"/></transform>
        <emitter type="area"><rgb name="radiance" value="12, 11, 9"/></emitter>
    </shape>
    <emitter type="point">
        <point name="position" x="1.2" y="2.5" z="1.5"/>
        <rgb name="intensity" value="2, 2, 2.5"/>
    </emitter>
</scene>
