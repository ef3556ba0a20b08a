<scene version="3.0.0">
    <!-- spot.obj (UV seams welded), rough plastic -->
    <default name="spp" value="64"/>
    <default name="resx" value="320"/>
    <default name="resy" value="240"/>
    <default name="shading" value="true"/>
    <default name="method" value="paper"/>

    <integrator type="path">
        <integer name="max_depth" value="8"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="32"/>
        <transform name="to_world">
            <lookat origin="3.4, -3.9, 2.1" target="0, 0.05, 0.62" up="0, 0, 1"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$resx"/>
            <integer name="height" value="$resy"/>
            <rfilter type="gaussian"/>
        </film>
    </sensor>

    <shape type="spherepatch">
        <string name="shading" value="$shading"/>
        <string name="filename" value="meshes/spot.obj"/>
        <string name="normals" value="file"/>
        <string name="method" value="$method"/>
        <transform name="to_world">
            <rotate x="1" angle="90"/>
            <rotate z="1" angle="160"/>
            <translate value="0, 0, 0.737"/>
        </transform>
        <bsdf type="roughplastic">
            <rgb name="diffuse_reflectance" value="0.8, 0.42, 0.25"/>
            <float name="alpha" value="0.15"/>
        </bsdf>
    </shape>

    <!-- floor -->
    <shape type="rectangle">
        <transform name="to_world">
            <scale value="6"/>
            <translate value="0, 0, 0"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.55, 0.55, 0.52"/>
        </bsdf>
    </shape>

    <!-- key light: an area light up and to the side -->
    <shape type="rectangle">
        <transform name="to_world">
            <scale value="1.2"/>
            <lookat origin="1.5, -3, 4" target="0, 0.05, 0.62" up="0, 0, 1"/>
        </transform>
        <emitter type="area">
            <rgb name="radiance" value="9, 9, 8.5"/>
        </emitter>
    </shape>

    <!-- soft sky -->
    <emitter type="constant">
        <rgb name="radiance" value="0.25, 0.27, 0.32"/>
    </emitter>
</scene>
