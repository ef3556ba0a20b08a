<scene version="3.0.0">
    <!-- Utah teapot (open boundaries, Gouraud normals), rough gold -->
    <default name="spp" value="64"/>
    <default name="resx" value="320"/>
    <default name="resy" value="240"/>
    <default name="shading" value="true"/>
    <default name="method" value="paper"/>

    <integrator type="path">
        <integer name="max_depth" value="8"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="35"/>
        <transform name="to_world">
            <lookat origin="9, -9, 6.5" target="0.2, 0, 1.4" up="0, 0, 1"/>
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
        <string name="filename" value="meshes/teapot.obj"/>
        <string name="normals" value="gouraud"/>
        <string name="method" value="$method"/>
        <transform name="to_world">
            <rotate x="1" angle="90"/>
        </transform>
        <bsdf type="roughconductor">
            <string name="material" value="Au"/>
            <float name="alpha" value="0.12"/>
        </bsdf>
    </shape>

    <!-- floor -->
    <shape type="rectangle">
        <transform name="to_world">
            <scale value="20"/>
            <translate value="0, 0, 0"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.55, 0.55, 0.52"/>
        </bsdf>
    </shape>

    <!-- key light: an area light up and to the side -->
    <shape type="rectangle">
        <transform name="to_world">
            <scale value="4"/>
            <lookat origin="6, -10, 14" target="0.2, 0, 1.4" up="0, 0, 1"/>
        </transform>
        <emitter type="area">
            <rgb name="radiance" value="6, 6, 5.7"/>
        </emitter>
    </shape>

    <!-- soft sky -->
    <emitter type="constant">
        <rgb name="radiance" value="0.25, 0.27, 0.32"/>
    </emitter>
</scene>
